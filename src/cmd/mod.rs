//! One module per subcommand.

pub mod bench;
pub mod host;
pub mod model;
pub mod process;
pub mod render;
pub mod run;
pub mod score;
pub mod sim;
pub mod suite;
pub mod train;
