//! `PolicyConfig`: every hyper-parameter of the model, with the two presets.
//!
//! `reference` is NaviBridger exactly as `train/config/navibridge.yaml` builds it (spec §1.2, §2, §3);
//! `small` is a CPU-trainable variant for the simulator demo. A config is data (serde, TOML/JSON);
//! [`PolicyConfig::validate`] refuses anything the model cannot be built with, naming the field.

use serde::{Deserialize, Serialize};

use crate::actions::ActionStats;
use crate::error::{PolicyError, Result};

/// The whole model configuration. Saved beside every checkpoint so that a record is never loaded
/// into a model of another shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// Image size fed to the encoders, `[width, height]` in pixels (reference: 96×96).
    pub image_size: [usize; 2],
    /// Number of *past* context frames; the model sees `context_size + 1` frames (reference: 3).
    pub context_size: usize,
    /// Number of predicted waypoints (reference: 8).
    pub len_traj_pred: usize,
    /// Which generative method the action head uses: the DDBM bridge or the NoMaD DDPM baseline.
    pub method: Method,
    /// Vision encoder (backbones + transformer).
    pub encoder: EncoderConfig,
    /// Denoiser network.
    pub unet: UnetConfig,
    /// DDBM VE bridge (used when `method = bridge`).
    pub bridge: BridgeConfig,
    /// DDPM scheduler (used when `method = ddpm`).
    pub ddpm: DdpmConfig,
    /// The prior that produces x_T (bridge only).
    pub prior: PriorConfig,
    /// Min/max of the normalised waypoint deltas, for mapping actions to [-1, 1].
    pub action_stats: ActionStats,
    /// Loss weights.
    pub loss: LossConfig,
}

/// The generative method of the action head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// NaviBridger: a denoising diffusion bridge from a prior sample to the expert action.
    Bridge,
    /// NoMaD baseline: DDPM from Gaussian noise with ε-prediction.
    Ddpm,
}

/// Vision encoder: per-frame observation backbone, [current ‖ goal] backbone, transformer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// The CNN run on each frame (3 channels) and on [current ‖ goal] (6 channels).
    pub backbone: BackboneConfig,
    /// Token width after the Linear projections and inside the transformer (reference: 256).
    pub encoding_size: usize,
    /// Attention heads per transformer layer (reference: 4).
    pub num_heads: usize,
    /// Transformer layers (reference: 4).
    pub num_layers: usize,
    /// Feed-forward width as a multiple of `encoding_size` (reference: 4 → 1024).
    pub ff_dim_factor: usize,
    /// Dropout inside the transformer (attention probabilities, residual branches), training only.
    pub dropout: f64,
}

/// The image backbone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum BackboneConfig {
    /// EfficientNet-B0 with GroupNorm and TF "static same" padding precomputed for 224 px (spec §2.1).
    EfficientNetB0 {
        /// Dropout before the projection, training only (reference: 0.2).
        dropout: f64,
        /// Maximum drop-connect (stochastic depth) rate, scaled by block index / 16 (reference: 0.2).
        drop_connect: f64,
    },
    /// A plain strided CNN for CPU training: each stage is Conv3×3 stride 2 → GroupNorm → SiLU.
    SmallCnn {
        /// Output channels per stage; the last one is the feature width fed to the projection.
        channels: Vec<usize>,
        /// Channels per GroupNorm group (groups = channels / this).
        features_per_group: usize,
        /// Dropout before the projection, training only.
        dropout: f64,
    },
}

/// `ConditionalUnet1D` (diffusion_policy) hyper-parameters (spec §2.4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnetConfig {
    /// Channel widths of the down path (reference: [64, 128, 256]).
    pub down_dims: Vec<usize>,
    /// Width of the sinusoidal noise-level embedding (reference: 256).
    pub diffusion_step_embed_dim: usize,
    /// Conv kernel size in the residual blocks (reference: 3).
    pub kernel_size: usize,
    /// GroupNorm groups in every Conv1dBlock (reference: 8).
    pub n_groups: usize,
    /// FiLM with scale and bias (`true`) or bias only (`false`, the reference).
    pub cond_predict_scale: bool,
}

/// DDBM VE bridge (spec §3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeConfig {
    /// σ_d, the data standard deviation at x_0 (reference: 0.5).
    pub sigma_data: f64,
    /// σ_dT, the data standard deviation at x_T (reference: 0.5).
    pub sigma_data_end: f64,
    /// T = σ_max, the bridge's end time (reference: 10).
    pub sigma_max: f64,
    /// Smallest σ of the sampling grid (reference: 0.002).
    pub sigma_min: f64,
    /// Karras grid exponent ρ (reference: 7).
    pub rho: f64,
    /// Fraction of each step taken as a stochastic downward half-step (reference: 0.33; 0 disables).
    pub churn_step_ratio: f64,
    /// Weight w of the h-transform term in the ODE drift (reference: 1).
    pub guidance: f64,
    /// Clamp the denoiser output and the final sample to [-1, 1] (reference: true).
    pub clip_denoised: bool,
    /// Default number of sampling steps k (reference: 10).
    pub steps: usize,
    /// The sampler that walks the σ grid (the reference: Heun with churn).
    pub sampler: SamplerKind,
    /// How σ is drawn in training.
    pub sigma_sampler: SigmaSampler,
    /// The last nonzero σ of the sampling grid; `None` is `sigma_min` (the reference). A larger
    /// value keeps a few-step sampler from collapsing onto the conditional mean: with k = 2 the
    /// grid is [σ_max, this, 0], and the exact-denoiser tests show 0.1 keeps both modes of a
    /// two-way choice where 0.002 returns their mean.
    #[serde(default)]
    pub sampler_sigma_min: Option<f64>,
}

/// How the bridge sampler moves from x_T to x_0 along the σ grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SamplerKind {
    /// Heun (2nd order) on the probability-flow ODE, with the reference's churn half-step and a
    /// final Euler step to σ = 0 — what the reference always runs (3k − 1 network calls). Right
    /// at k ≥ 7; noise at k ≤ 2 and too wide at k = 4 (`shared/reference/sampler`).
    Heun,
    /// First-order Euler steps on the same ODE (with churn when the ratio is positive).
    Euler,
    /// Bridge ancestral sampling, k network calls: x_s ~ q(x_s | x_t, x̂_0), the Brownian bridge
    /// between (0, x̂_0) and (t², x_t). The bridge is Markov, so x_T drops out and a denoiser
    /// that never sees x_T is enough. Keeps the mean and both modes of a choice at every k ≥ 4.
    Ancestral,
    /// DBIM (Zheng et al., "Diffusion Bridge Implicit Models", η = 0), k network calls: the first
    /// step draws fresh "booting" noise, later steps reuse the implied noise deterministically.
    Dbim,
}

impl SamplerKind {
    /// Every kind, in the order reports list them.
    pub const ALL: [SamplerKind; 4] = [Self::Heun, Self::Euler, Self::Ancestral, Self::Dbim];

    /// The config/CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Heun => "heun",
            Self::Euler => "euler",
            Self::Ancestral => "ancestral",
            Self::Dbim => "dbim",
        }
    }
}

impl std::str::FromStr for SamplerKind {
    type Err = PolicyError;
    fn from_str(s: &str) -> Result<Self> {
        Self::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| {
            PolicyError::config(
                "bridge.sampler",
                format!("unknown sampler `{s}` (expected heun, euler, ancestral or dbim)"),
            )
        })
    }
}

impl std::fmt::Display for SamplerKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The training-time σ distribution.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SigmaSampler {
    /// The reference's `UniformSampler`: integers {0, …, n−1} used directly as σ (σ = 0 is wasted).
    Integers {
        /// n (reference: 10).
        num_timesteps: usize,
    },
    /// DDBM's `real-uniform`: σ ~ U[σ_min, σ_max).
    Continuous,
    /// EDM's log-normal: ln σ ~ N(p_mean, p_std²), clamped to [σ_min, σ_max − 1e-4]. Puts the
    /// training where the sampler decides the action's shape (σ ≲ 1), which the uniform choices
    /// visit 10 % of the time or never.
    LogNormal {
        /// Mean of ln σ (EDM: −1.2).
        p_mean: f64,
        /// Standard deviation of ln σ (EDM: 1.2).
        p_std: f64,
    },
    /// Exactly the σ values the configured sampler queries: k uniform in 1..=max_steps, then one
    /// of that grid's k nonzero levels uniformly.
    SamplerGrid {
        /// Largest step count the policy will be sampled with.
        max_steps: usize,
    },
    /// Log-normal, and with probability `grid_fraction` a σ of the sampler's grid instead. The
    /// log-normal alone almost never reaches σ ≈ σ_max, where every sampler takes its first step
    /// and a one- or two-step sampler takes its whole answer from.
    LogNormalAndGrid {
        /// Mean of ln σ.
        p_mean: f64,
        /// Standard deviation of ln σ.
        p_std: f64,
        /// Share of σ drawn from the sampler's grids.
        grid_fraction: f64,
        /// Largest step count the policy will be sampled with.
        max_steps: usize,
    },
}

impl SigmaSampler {
    /// The short name used in reports.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Integers { .. } => "integers",
            Self::Continuous => "continuous",
            Self::LogNormal { .. } => "log_normal",
            Self::SamplerGrid { .. } => "sampler_grid",
            Self::LogNormalAndGrid { .. } => "log_normal_and_grid",
        }
    }
}

/// NoMaD's `DDPMScheduler(num_train_timesteps, squaredcos_cap_v2, clip_sample, epsilon)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DdpmConfig {
    /// Training timesteps (reference: 10).
    pub num_train_timesteps: usize,
    /// Clamp the predicted x_0 to [-1, 1] in each step (reference: true).
    pub clip_sample: bool,
}

/// Which prior generates x_T for the bridge.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PriorKind {
    /// x_T ~ N(0, I).
    Gaussian,
    /// The rule-based ("handcraft") parabola from the states head.
    Rule,
    /// A sample from the pre-trained CVAE decoder.
    Cvae,
}

impl std::str::FromStr for PriorKind {
    type Err = PolicyError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "gaussian" => Ok(Self::Gaussian),
            "rule" | "handcraft" => Ok(Self::Rule),
            "cvae" | "learned" => Ok(Self::Cvae),
            other => Err(PolicyError::config(
                "prior.kind",
                format!("unknown prior `{other}` (expected gaussian, rule or cvae)"),
            )),
        }
    }
}

impl std::fmt::Display for PriorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Gaussian => "gaussian",
            Self::Rule => "rule",
            Self::Cvae => "cvae",
        })
    }
}

/// Prior selection and the parameters of the rule-based and CVAE priors (spec §4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorConfig {
    /// The prior used in training and, unless overridden, at inference.
    pub kind: PriorKind,
    /// Rule-based prior.
    pub rule: RulePriorConfig,
    /// CVAE prior.
    pub cvae: CvaePriorConfig,
}

/// Rule-based prior (spec §4.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RulePriorConfig {
    /// Direction classes (reference: 5).
    pub class_num: usize,
    /// Angle bins in degrees, `[lo, hi)`, measured counter-clockwise from the forward axis.
    pub angle_ranges: Vec<[f64; 2]>,
    /// Angle std (degrees) at full confidence (reference: 5).
    pub min_std_angle: f64,
    /// Angle std (degrees) at zero confidence (reference: 20).
    pub max_std_angle: f64,
    /// Length std at full confidence (reference: 1).
    pub min_std_length: f64,
    /// Length std at zero confidence (reference: 5).
    pub max_std_length: f64,
    /// Build the parabola in the robot frame (x forward, y left). `false` reproduces the reference's
    /// (y, x) swap (spec §4.2 step 8, §10 #6).
    pub fixed_axes: bool,
}

/// What the CVAE is conditioned on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CvaeCondition {
    /// The raw normalised context images, flattened (the reference: 110,592 inputs at 96×96).
    Pixels,
    /// The encoder's context vector c (`encoding_size` inputs); much smaller, needs a trained encoder.
    Context,
}

/// CVAE prior (spec §4.3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CvaePriorConfig {
    /// Condition input.
    pub condition: CvaeCondition,
    /// Hidden width of the encoder and decoder MLPs (reference: 512).
    pub hidden: usize,
    /// Latent dimension (reference: 64).
    pub latent_dim: usize,
    /// Hidden layers after the first (reference: 3 → Linear, [Linear]×2, Linear).
    pub layers: usize,
    /// Weight of the reconstruction MSE (reference: 10).
    pub rec_weight: f64,
    /// KL β added per training call (reference: 1e-4).
    pub kl_beta_step: f64,
    /// KL β cap (reference: 0.1).
    pub kl_beta_max: f64,
}

/// Loss weights (spec §5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// α: weight of the distance loss; the action loss gets 1 − α (reference: 1e-4).
    pub alpha: f64,
    /// Upper bound of the distance labels; samples at or above it carry no action loss (reference: 20).
    pub max_dist_cat: usize,
    /// Which samples the distance loss regresses.
    #[serde(default)]
    pub distance_mask: DistanceMask,
}

/// Which samples the distance head is regressed on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DistanceMask {
    /// The reference: the MSE is reduced over the batch before the goal mask is applied, so
    /// samples whose goal was masked (the distance is unobservable) are regressed too and pull
    /// the head towards the label mean (spec §5).
    #[default]
    Reference,
    /// Only samples whose goal the encoder saw carry distance loss.
    GoalVisible,
}

impl PolicyConfig {
    /// NaviBridger exactly as the official `navibridge.yaml` (Gaussian prior).
    pub fn reference() -> Self {
        Self {
            image_size: [96, 96],
            context_size: 3,
            len_traj_pred: 8,
            method: Method::Bridge,
            encoder: EncoderConfig {
                backbone: BackboneConfig::EfficientNetB0 { dropout: 0.2, drop_connect: 0.2 },
                encoding_size: 256,
                num_heads: 4,
                num_layers: 4,
                ff_dim_factor: 4,
                dropout: 0.1,
            },
            unet: UnetConfig {
                down_dims: vec![64, 128, 256],
                diffusion_step_embed_dim: 256,
                kernel_size: 3,
                n_groups: 8,
                cond_predict_scale: false,
            },
            bridge: BridgeConfig::reference(),
            ddpm: DdpmConfig { num_train_timesteps: 10, clip_sample: true },
            prior: PriorConfig {
                kind: PriorKind::Gaussian,
                rule: RulePriorConfig::reference(),
                cvae: CvaePriorConfig {
                    condition: CvaeCondition::Pixels,
                    hidden: 512,
                    latent_dim: 64,
                    layers: 3,
                    rec_weight: 10.0,
                    kl_beta_step: 1e-4,
                    kl_beta_max: 0.1,
                },
            },
            action_stats: ActionStats::reference(),
            loss: LossConfig { alpha: 1e-4, max_dist_cat: 20, distance_mask: DistanceMask::Reference },
        }
    }

    /// CPU-trainable preset for the simulator demo: a small strided CNN, a 2-layer transformer of
    /// width 128, a narrower UNet, and a CVAE on the context vector instead of raw pixels.
    pub fn small() -> Self {
        let mut c = Self::reference();
        c.encoder = EncoderConfig {
            backbone: BackboneConfig::SmallCnn { channels: vec![16, 32, 64, 128], features_per_group: 8, dropout: 0.1 },
            encoding_size: 128,
            num_heads: 4,
            num_layers: 2,
            ff_dim_factor: 4,
            dropout: 0.1,
        };
        c.unet = UnetConfig {
            down_dims: vec![32, 64, 128],
            diffusion_step_embed_dim: 64,
            kernel_size: 3,
            n_groups: 8,
            cond_predict_scale: false,
        };
        c.prior.cvae.condition = CvaeCondition::Context;
        c.prior.cvae.hidden = 256;
        c.prior.cvae.latent_dim = 16;
        // Chosen by measurement (docs/results.md): the one-call ancestral sampler on a grid that
        // ends at σ = 0.1 is right at every k with an exact denoiser (bridge/exact_tests.rs);
        // training σ is log-normal where the action's shape is decided, plus 20 % on the
        // sampler's own grid (without it σ ≈ σ_max, the first step of every sampler and the
        // whole answer at k ≤ 2, is never trained: held-out k = 2 action MSE 1.99 → 0.42, k = 4
        // 0.51 → 0.45 at 600 steps); the distance head learns only from
        // samples whose goal it can see, with a weight that lets it shape the encoder.
        c.bridge.sampler = SamplerKind::Ancestral;
        c.bridge.sampler_sigma_min = Some(0.1);
        c.bridge.sigma_sampler =
            SigmaSampler::LogNormalAndGrid { p_mean: -1.2, p_std: 1.2, grid_fraction: 0.2, max_steps: 10 };
        c.loss.distance_mask = DistanceMask::GoalVisible;
        c.loss.alpha = 0.01;
        c
    }

    /// A preset by name (`reference` or `small`).
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "reference" => Ok(Self::reference()),
            "small" => Ok(Self::small()),
            other => Err(PolicyError::config(
                "preset",
                format!("unknown preset `{other}` (expected `reference` or `small`)"),
            )),
        }
    }

    /// Frames the model sees per sample (`context_size + 1`).
    pub fn num_frames(&self) -> usize {
        self.context_size + 1
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        let [w, h] = self.image_size;
        if w < 16 || h < 16 || w > 1024 || h > 1024 {
            return Err(PolicyError::config("image_size", "must be within 16..=1024 pixels per side"));
        }
        if self.context_size > 16 {
            return Err(PolicyError::config("context_size", "must be at most 16"));
        }
        if self.len_traj_pred < 2 || self.len_traj_pred > 64 {
            return Err(PolicyError::config("len_traj_pred", "must be within 2..=64"));
        }
        self.encoder.validate()?;
        self.unet.validate(self.len_traj_pred)?;
        self.bridge.validate()?;
        if self.ddpm.num_train_timesteps == 0 || self.ddpm.num_train_timesteps > 1000 {
            return Err(PolicyError::config("ddpm.num_train_timesteps", "must be within 1..=1000"));
        }
        self.prior.rule.validate()?;
        self.prior.cvae.validate()?;
        self.action_stats.validate()?;
        if !(0.0..=1.0).contains(&self.loss.alpha) {
            return Err(PolicyError::config("loss.alpha", "must be within [0, 1]"));
        }
        if self.loss.max_dist_cat == 0 {
            return Err(PolicyError::config("loss.max_dist_cat", "must be positive"));
        }
        Ok(())
    }
}

fn check_prob(field: &str, p: f64) -> Result<()> {
    if p.is_finite() && (0.0..1.0).contains(&p) {
        Ok(())
    } else {
        Err(PolicyError::config(field, format!("must be a probability in [0, 1), got {p}")))
    }
}

impl EncoderConfig {
    /// Checks the encoder fields.
    pub fn validate(&self) -> Result<()> {
        match &self.backbone {
            BackboneConfig::EfficientNetB0 { dropout, drop_connect } => {
                check_prob("encoder.backbone.dropout", *dropout)?;
                check_prob("encoder.backbone.drop_connect", *drop_connect)?;
            }
            BackboneConfig::SmallCnn { channels, features_per_group, dropout } => {
                if channels.is_empty() || channels.len() > 8 {
                    return Err(PolicyError::config("encoder.backbone.channels", "needs 1..=8 stages"));
                }
                if *features_per_group == 0
                    || channels.iter().any(|c| *c == 0 || !c.is_multiple_of(*features_per_group))
                {
                    return Err(PolicyError::config(
                        "encoder.backbone.channels",
                        "every stage width must be a positive multiple of features_per_group",
                    ));
                }
                check_prob("encoder.backbone.dropout", *dropout)?;
            }
        }
        if self.encoding_size == 0 || self.num_heads == 0 || !self.encoding_size.is_multiple_of(self.num_heads) {
            return Err(PolicyError::config("encoder.encoding_size", "must be a positive multiple of num_heads"));
        }
        if !self.encoding_size.is_multiple_of(2) {
            return Err(PolicyError::config("encoder.encoding_size", "must be even (sinusoidal encoding)"));
        }
        if self.num_layers == 0 || self.num_layers > 32 {
            return Err(PolicyError::config("encoder.num_layers", "must be within 1..=32"));
        }
        if self.ff_dim_factor == 0 {
            return Err(PolicyError::config("encoder.ff_dim_factor", "must be positive"));
        }
        check_prob("encoder.dropout", self.dropout)
    }
}

impl UnetConfig {
    /// Checks the UNet fields against the horizon it must process.
    pub fn validate(&self, len_traj_pred: usize) -> Result<()> {
        if self.down_dims.len() < 2 || self.down_dims.len() > 5 {
            return Err(PolicyError::config("unet.down_dims", "needs 2..=5 levels"));
        }
        if self.down_dims.iter().any(|d| *d == 0 || !d.is_multiple_of(self.n_groups.max(1))) {
            return Err(PolicyError::config("unet.down_dims", "every width must be a positive multiple of n_groups"));
        }
        if self.n_groups == 0 {
            return Err(PolicyError::config("unet.n_groups", "must be positive"));
        }
        // Each level but the last halves the horizon; the up path must land on the same length.
        let downs = self.down_dims.len() - 1;
        if !len_traj_pred.is_multiple_of(1 << downs) {
            return Err(PolicyError::config(
                "unet.down_dims",
                format!("len_traj_pred {len_traj_pred} must be divisible by 2^{downs}"),
            ));
        }
        if self.diffusion_step_embed_dim < 4 || !self.diffusion_step_embed_dim.is_multiple_of(2) {
            return Err(PolicyError::config("unet.diffusion_step_embed_dim", "must be even and at least 4"));
        }
        if self.kernel_size.is_multiple_of(2) {
            return Err(PolicyError::config("unet.kernel_size", "must be odd"));
        }
        Ok(())
    }
}

impl BridgeConfig {
    /// The reference's `create_diffusion` values.
    pub fn reference() -> Self {
        Self {
            sigma_data: 0.5,
            sigma_data_end: 0.5,
            sigma_max: 10.0,
            sigma_min: 0.002,
            rho: 7.0,
            churn_step_ratio: 0.33,
            guidance: 1.0,
            clip_denoised: true,
            steps: 10,
            sampler: SamplerKind::Heun,
            sigma_sampler: SigmaSampler::Integers { num_timesteps: 10 },
            sampler_sigma_min: None,
        }
    }

    /// Checks the bridge fields.
    pub fn validate(&self) -> Result<()> {
        let pos = |f: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(PolicyError::config(f, format!("must be finite and positive, got {v}")))
            }
        };
        pos("bridge.sigma_data", self.sigma_data)?;
        pos("bridge.sigma_data_end", self.sigma_data_end)?;
        pos("bridge.sigma_max", self.sigma_max)?;
        pos("bridge.sigma_min", self.sigma_min)?;
        pos("bridge.rho", self.rho)?;
        if self.sigma_min >= self.sigma_max - 1e-4 {
            return Err(PolicyError::config("bridge.sigma_min", "must be below sigma_max - 1e-4"));
        }
        if !(0.0..1.0).contains(&self.churn_step_ratio) {
            return Err(PolicyError::config("bridge.churn_step_ratio", "must be within [0, 1)"));
        }
        if !self.guidance.is_finite() {
            return Err(PolicyError::config("bridge.guidance", "must be finite"));
        }
        if self.steps == 0 || self.steps > 1000 {
            return Err(PolicyError::config("bridge.steps", "must be within 1..=1000"));
        }
        match self.sigma_sampler {
            SigmaSampler::Integers { num_timesteps }
                if num_timesteps < 2 || num_timesteps as f64 > self.sigma_max + 1.0 =>
            {
                return Err(PolicyError::config(
                    "bridge.sigma_sampler.num_timesteps",
                    "must be at least 2 and at most sigma_max + 1",
                ));
            }
            SigmaSampler::LogNormal { p_mean, p_std } if !log_normal_ok(p_mean, p_std) => {
                return Err(PolicyError::config(
                    "bridge.sigma_sampler",
                    format!("log-normal needs a finite p_mean and a positive p_std, got {p_mean}, {p_std}"),
                ));
            }
            SigmaSampler::SamplerGrid { max_steps } if max_steps == 0 || max_steps > 1000 => {
                return Err(PolicyError::config("bridge.sigma_sampler.max_steps", "must be within 1..=1000"));
            }
            SigmaSampler::LogNormalAndGrid { p_mean, p_std, grid_fraction, max_steps }
                if !log_normal_ok(p_mean, p_std)
                    || !(0.0..=1.0).contains(&grid_fraction)
                    || max_steps == 0
                    || max_steps > 1000 =>
            {
                return Err(PolicyError::config(
                    "bridge.sigma_sampler",
                    "log_normal_and_grid needs a finite p_mean, a positive p_std, grid_fraction in [0, 1] and max_steps in 1..=1000",
                ));
            }
            _ => {}
        }
        if let Some(last) = self.sampler_sigma_min
            && !(last.is_finite() && last > 0.0 && last < self.sigma_max - 1e-4)
        {
            return Err(PolicyError::config(
                "bridge.sampler_sigma_min",
                format!("must be positive and below sigma_max - 1e-4, got {last}"),
            ));
        }
        Ok(())
    }
}

/// A usable log-normal: finite mean, finite positive standard deviation.
fn log_normal_ok(p_mean: f64, p_std: f64) -> bool {
    p_mean.is_finite() && p_std.is_finite() && p_std > 0.0
}

impl RulePriorConfig {
    /// The reference's handcraft prior parameters.
    pub fn reference() -> Self {
        Self {
            class_num: 5,
            angle_ranges: vec![[0.0, 67.5], [67.5, 112.5], [112.5, 180.0], [180.0, 270.0], [270.0, 360.0]],
            min_std_angle: 5.0,
            max_std_angle: 20.0,
            min_std_length: 1.0,
            max_std_length: 5.0,
            fixed_axes: false,
        }
    }

    /// Checks the rule-prior fields.
    pub fn validate(&self) -> Result<()> {
        if self.class_num == 0 || self.angle_ranges.len() != self.class_num {
            return Err(PolicyError::config("prior.rule.angle_ranges", "needs exactly class_num bins"));
        }
        if self.angle_ranges.iter().any(|[lo, hi]| lo >= hi || lo.is_nan() || hi.is_nan() || *lo < 0.0 || *hi > 360.0) {
            return Err(PolicyError::config("prior.rule.angle_ranges", "each bin must be [lo, hi) within [0, 360]"));
        }
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        if !ok(self.min_std_angle) || !ok(self.max_std_angle) || !ok(self.min_std_length) || !ok(self.max_std_length) {
            return Err(PolicyError::config("prior.rule", "standard deviations must be finite and non-negative"));
        }
        Ok(())
    }
}

impl CvaePriorConfig {
    /// Checks the CVAE fields.
    pub fn validate(&self) -> Result<()> {
        if self.hidden == 0 || self.latent_dim == 0 || self.layers == 0 || self.layers > 16 {
            return Err(PolicyError::config("prior.cvae", "hidden, latent_dim must be positive; layers within 1..=16"));
        }
        if !(self.rec_weight.is_finite() && self.kl_beta_step >= 0.0 && self.kl_beta_max >= 0.0) {
            return Err(PolicyError::config("prior.cvae", "weights must be finite and non-negative"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate() {
        PolicyConfig::reference().validate().unwrap();
        PolicyConfig::small().validate().unwrap();
    }

    #[test]
    fn json_round_trip() {
        let c = PolicyConfig::small();
        let s = serde_json::to_string_pretty(&c).unwrap();
        let back: PolicyConfig = serde_json::from_str(&s).unwrap();
        assert_eq!(c, back);
    }

    #[test]
    fn bad_fields_are_named() {
        let mut c = PolicyConfig::reference();
        c.unet.down_dims = vec![64, 128, 256, 512, 1024];
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("unet.down_dims"), "{e}");

        let mut c = PolicyConfig::reference();
        c.encoder.num_heads = 3;
        assert!(c.validate().unwrap_err().to_string().contains("encoder.encoding_size"));

        let mut c = PolicyConfig::reference();
        c.bridge.churn_step_ratio = 1.5;
        assert!(c.validate().unwrap_err().to_string().contains("churn_step_ratio"));

        let mut c = PolicyConfig::reference();
        c.action_stats.max[0] = c.action_stats.min[0];
        assert!(c.validate().unwrap_err().to_string().contains("action_stats"));
    }

    #[test]
    fn unknown_fields_are_refused() {
        let mut v = serde_json::to_value(PolicyConfig::reference()).unwrap();
        v["bogus"] = serde_json::json!(1);
        let e = serde_json::from_value::<PolicyConfig>(v).unwrap_err().to_string();
        assert!(e.contains("bogus"), "{e}");
    }
}
