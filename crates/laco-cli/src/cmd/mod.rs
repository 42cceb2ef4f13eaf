//! One module per subcommand.

pub mod bench;
pub mod score;
pub mod sim;
