//! LACO, the paper's method (Sec. 4), inside the agent: ILD latent decoding (this step);
//! CHSA token selection, SSKD depth and asymmetric fusion come with issue 5.

pub mod ild;
