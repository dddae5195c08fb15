//! The actor side of FAM-HGNN: the obstacle-avoidance world, its graph and
//! fuzzy attention, and the policies that drive it.
//!
//! Data flow: a [`world::World`] steps the robot on rapier2d; a
//! [`observation::GraphObservation`] reads its nodes and the [`fam::Fam`]
//! attention of every edge; a [`policy::Policy`] (the [`apf::Apf`] baseline or
//! a learned network) turns that into wheel commands.

#![deny(missing_docs)]

pub mod actor_process;
pub mod apf;
pub mod bench;
pub mod collector;
pub mod config;
pub mod eval;
pub mod fam;
pub mod fam_io;
pub mod graph;
pub mod log;
pub mod network_policy;
pub mod observation;
pub mod policy;
#[cfg(feature = "zenoh")]
pub mod remote;
pub mod render;
pub mod seed;
pub mod transport;
pub mod world;
