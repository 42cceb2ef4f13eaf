//! laco-sim: the closed-loop 2D urban world every other part of LACO runs in.
//!
//! Data flow: a [`map`] (from TOML) gives lanes, junctions, sidewalks and static
//! geometry; the world holds actors in rapier2d; sensors ray-cast through it;
//! drivers turn observations into controls; criteria turn what happened into
//! an episode summary, which [`scoring`] turns into RC / IS / DS.

pub mod actors;
pub mod config;
pub mod criteria;
pub mod driver;
pub mod episode;
pub mod error;
pub mod expert;
pub mod geom;
pub mod map;
pub mod observation;
pub mod physics;
pub mod route;
pub mod rules;
pub mod scenario;
pub mod scoring;
pub mod sensors;
pub mod suite;
pub mod world;
