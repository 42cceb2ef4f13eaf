//! LACO, the paper's method (Sec. 4), inside the agent: ILD latent decoding ([`ild`]) and
//! CHSA token selection ([`chsa`]); SSKD depth and asymmetric fusion come with issue 5.

pub mod chsa;
pub mod ild;
