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
//! - [`bridge`]: DDBM VE bridge — preconditioning, loss, σ grids, Heun/Euler sampler.
//! - [`ddpm`]: the NoMaD DDPM baseline scheduler.
//! - [`prior`]: Gaussian, rule-based and CVAE priors producing x_T.
//!
//! The crate never picks a device: callers pass a `burn::tensor::Device` (see [`device`]).

#![deny(missing_docs)]

pub mod actions;
pub mod bridge;
pub mod config;
pub mod ddpm;
pub mod device;
pub mod encoder;
pub mod error;
pub mod heads;
pub mod prior;
pub mod unet;

pub use actions::ActionStats;
pub use config::{Method, PolicyConfig, PriorKind};
pub use error::{PolicyError, Result};
