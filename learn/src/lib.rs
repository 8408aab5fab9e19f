//! Optim-FKD learning: the model contract (frame, tensor layout), the `ForwardModel` trait with the models
//! that need no learning, and (growing) the dataset, recurrent training, ONNX export and inference.

pub mod bands;
pub mod dataset;
pub mod evaluate;
pub mod features;
pub mod frame;
pub mod mlp;
pub mod model;
#[cfg(feature = "train")]
pub mod native;
pub mod onnx_export;
pub mod onnx_model;
#[cfg(feature = "train")]
pub mod train;
