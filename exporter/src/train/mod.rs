//! Training the EconomicGrasp network in candle (CPU): the network, the sparse convolution as a
//! custom op with a hand-written backward, the training-time label assignment and losses, and
//! the training loop with its checkpoints.

pub mod assign;
pub mod loss;
pub mod sparse_conv_op;
