//! LACO, the paper's method (Sec. 4), inside the agent: ILD latent decoding ([`ild`]),
//! CHSA token selection ([`chsa`]), SSKD depth ([`sskd`]) and the receiver's asymmetric
//! fusion ([`fusion`]). [`crate::comm`] runs them per tick and puts them on the wire.

pub mod chsa;
pub mod fusion;
pub mod ild;
pub mod sskd;
