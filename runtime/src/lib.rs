//! econgrasp runtime: CPU inference for EconomicGrasp (ECCV 2024) 6-DoF grasp detection.
//!
//! Everything inference needs lives here and the exporter imports it: the model file format,
//! the geometry (voxels, kernel maps, views, cylinder grouping, gripper), the grasp record,
//! the kernels and the preallocated [`engine::Engine`].

pub mod attention;
pub mod backbone;
pub mod bench;
pub mod collision;
pub mod cpu_time;
pub mod cylinder;
pub mod decode;
pub mod engine;
pub mod fps;
#[doc(hidden)]
pub mod fuzz;
#[doc(hidden)]
pub mod golden;
pub mod grasp;
pub mod gripper;
pub mod heads;
pub mod input;
pub mod ipc;
pub mod kernel_map;
pub mod kernels;
pub mod memory_lock;
pub mod model_format;
pub mod nms;
pub mod nn;
pub mod output;
pub mod rng;
pub mod sparse_conv;
pub mod views;
pub mod voxel;
