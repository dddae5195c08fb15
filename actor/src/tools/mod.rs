//! The actor binary's tools: policy evaluation ([`eval`]), episode pictures
//! and animations ([`render`]), the attention rule by rule ([`explain`]),
//! the world benchmark ([`bench`]), FAM on given scenes ([`fam_io`]), and
//! the pictures' [`font`].

pub mod bench;
pub mod eval;
pub mod explain;
pub mod fam_io;
pub mod font;
pub mod render;
