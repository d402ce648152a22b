//! econgrasp exporter: synthetic GraspNet-style data, dense and economic labels, the
//! GraspNet-1Billion layout, evaluation with the GraspNet AP protocol, and model export.

pub mod data;
pub mod dataset;
pub mod dense;
pub mod economic;
pub mod economy;
pub mod eval;
pub mod export;
#[doc(hidden)]
pub mod fuzz;
pub mod graspnet;
pub mod import;
pub mod init;
pub mod labels;
pub mod mesh;
pub mod scene;
pub mod show;
pub mod synth;
pub mod tabletop;
pub mod train;
