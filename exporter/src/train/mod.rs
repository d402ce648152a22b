//! Training the EconomicGrasp network in candle (CPU): the network ([`net`]), the sparse
//! convolution as a custom op with a hand-written backward ([`sparse_conv_op`]), batches
//! ([`batch`]), the training-time label assignment ([`assign`]) and losses ([`loss`]), one
//! forward pass ([`step`]), Adam ([`adam`]), checkpoints ([`checkpoint`]) and the loop
//! ([`command`]).

pub mod adam;
pub mod assign;
pub mod batch;
pub mod batch_norm;
pub mod checkpoint;
pub mod command;
pub mod cpu;
pub mod loss;
pub mod net;
pub mod parity;
pub mod plot;
pub mod sparse_conv_op;
pub mod step;
