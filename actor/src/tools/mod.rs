//! The actor binary's tools: policy evaluation ([`eval`]), episode pictures
//! ([`render`]), the world benchmark ([`bench`]) and FAM on given scenes
//! ([`fam_io`]).

pub mod bench;
pub mod eval;
pub mod fam_io;
pub mod render;
