//! NaviBridger in Burn: the model every navifleet node runs.
//!
//! # Layout
//!
//! - [`config`]: `PolicyConfig` with the `reference` and `small` presets; validation.
//! - [`actions`]: waypoints ↔ normalised deltas (the space the generative head works in).
//! - [`encoder`]: EfficientNet-B0 / small CNN backbones, positional encoding, pre-LN transformer,
//!   masked pooling → context vector c.
//! - [`unet`]: `ConditionalUnet1D`, the denoiser F_θ, FiLM-conditioned on [noise level ‖ c].
//! - [`heads`]: temporal-distance head and the rule prior's states head.
//! - [`bridge`]: DDBM VE bridge — preconditioning, loss, σ distributions and grids, the reference
//!   Heun sampler and the one-call-per-step ancestral and DBIM samplers.
//! - [`diagnostics`]: held-out denoising error at the noise levels a sampler queries.
//! - [`ddpm`]: the NoMaD DDPM baseline scheduler.
//! - [`prior`]: Gaussian, rule-based and CVAE priors producing x_T.
//! - [`model`]: `NaviBridge`, the four-child network parallel to the official state dict.
//! - [`processor`]: uint8 images → normalised tensors; host batches → device batches.
//! - [`losses`]: the training objective of every method and prior, and the CVAE pre-training loss.
//! - [`inference`]: `Policy`: encode once, generate N action chunks, predict goal distances.
//! - [`navigate`]: the deployment loop — topological-map localisation, sub-goals, PD controller.
//! - [`checkpoint`]: strict safetensors + JSON sidecar I/O, atomic writes.
//! - `kernels`: fused CPU kernels (SiLU, Mish, GroupNorm + activation, depthwise conv; forward
//!   and backward) for the flex backend; [`set_fused_kernels`] switches them off.
//! - [`torch_state`]: official PyTorch state dicts (`.pth`, safetensors) in and out, strictly.
//!
//! The crate never picks a device: callers pass a `burn::tensor::Device` (see [`device`]).

#![deny(missing_docs)]

pub mod actions;
pub mod bridge;
pub mod checkpoint;
pub mod config;
pub mod ddpm;
pub mod device;
pub mod diagnostics;
pub mod dropout;
pub mod encoder;
pub mod error;
pub mod heads;
pub mod inference;
mod kernels;
pub mod losses;
pub mod model;
pub mod navigate;
pub mod prior;
pub mod processor;
pub mod torch_state;
pub mod train_step;
pub mod unet;

pub use actions::ActionStats;
pub use config::{Method, PolicyConfig, PriorKind, SamplerKind};
pub use error::{PolicyError, Result};
pub use inference::{EncodedContext, GenerateOptions, Generated, Policy};
pub use kernels::set_fused_kernels;
pub use model::NaviBridge;
