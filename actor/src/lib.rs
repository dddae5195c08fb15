//! The actor side of FAM-HGNN: the obstacle-avoidance world, its graph and
//! fuzzy attention, the policies that drive it, and the actor processes.
//!
//! Data flow: a [`world::World`] steps the robot on rapier2d; a
//! [`world::observation::GraphObservation`] reads its nodes and the
//! [`world::fam::Fam`] attention of every edge; a [`policy::Policy`] (the
//! APF baseline or a learned network) turns that into wheel commands. For
//! training, a [`collector::Collector`] steps a group of environments with
//! the policy network, and the [`process`]es send what it records to the
//! learner.

#![deny(missing_docs)]

pub mod cli;
pub mod collector;
pub mod log;
pub mod policy;
pub mod process;
pub mod tools;
pub mod world;
