//! `NaviBridge`: the trainable network, with the same four children as the official
//! `NaviBridge(nn.Module)` (spec §2): `vision_encoder`, `noise_pred_net`, `dist_pred_net`,
//! `states_pred_net`. The CVAE prior is a separate module with its own checkpoint, as in the
//! reference, because it is pre-trained and then frozen.

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::config::{CvaeCondition, PolicyConfig};
use crate::encoder::VisionEncoder;
use crate::error::Result;
use crate::heads::{DistanceHead, StatesHead};
use crate::prior::cvae::Cvae;
use crate::unet::ConditionalUnet1D;

/// The NaviBridger network (also the NoMaD network when `method = ddpm`; the states head is then
/// unused, as in the reference where every checkpoint carries it).
#[derive(Module, Debug)]
pub struct NaviBridge {
    /// Backbones + transformer → context vector c.
    pub vision_encoder: VisionEncoder,
    /// The denoiser F_θ (bridge) or ε-predictor (DDPM).
    pub noise_pred_net: ConditionalUnet1D,
    /// Temporal distance to the goal, for topological localisation.
    pub dist_pred_net: DistanceHead,
    /// Direction class + coarse trajectory, for the rule-based prior.
    pub states_pred_net: StatesHead,
}

/// Parameter counts per child, for reports and the parity tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParamCounts {
    /// Observation backbone.
    pub obs_encoder: usize,
    /// Goal backbone.
    pub goal_encoder: usize,
    /// Each of the two projections (obs and goal have the same shape).
    pub projection: usize,
    /// Transformer layers.
    pub transformer: usize,
    /// UNet.
    pub unet: usize,
    /// Distance head.
    pub distance_head: usize,
    /// States head.
    pub states_head: usize,
}

impl ParamCounts {
    /// Everything but the states head (the count the reference reports for non-rule priors).
    pub fn total_without_states(&self) -> usize {
        self.obs_encoder + self.goal_encoder + 2 * self.projection + self.transformer + self.unet + self.distance_head
    }
}

impl PolicyConfig {
    /// Builds the network on `device` after validating the config.
    pub fn init_model(&self, device: &Device) -> Result<NaviBridge> {
        self.validate()?;
        let e = self.encoder.encoding_size;
        Ok(NaviBridge {
            vision_encoder: self.encoder.try_init(self.num_frames(), device)?,
            noise_pred_net: self.unet.init(2, e, device),
            dist_pred_net: DistanceHead::init(e, device),
            states_pred_net: StatesHead::init(e, self.prior.rule.class_num, self.len_traj_pred, device),
        })
    }

    /// Builds the CVAE prior on `device`.
    pub fn init_cvae(&self, device: &Device) -> Result<Cvae> {
        self.validate()?;
        Ok(self.prior.cvae.init(self.prior.cvae.condition_dim(self), self.len_traj_pred, device))
    }
}

impl NaviBridge {
    /// Parameters per child.
    pub fn param_counts(&self) -> ParamCounts {
        let v = &self.vision_encoder;
        ParamCounts {
            obs_encoder: v.obs_encoder.num_params(),
            goal_encoder: v.goal_encoder.num_params(),
            projection: v.compress_obs_enc.num_params(),
            transformer: v.sa_encoder.num_params(),
            unet: self.noise_pred_net.num_params(),
            distance_head: self.dist_pred_net.num_params(),
            states_head: self.states_pred_net.num_params(),
        }
    }

    /// Predicted temporal distance for each context vector.
    ///
    /// # Shapes
    /// - `c`: `[B, E]` → `[B]`
    pub fn distance(&self, c: Tensor<2>) -> Tensor<1> {
        self.dist_pred_net.forward_flat(c)
    }
}

/// What the CVAE prior is conditioned on, computed from the batch: the flattened normalised
/// context images (`Pixels`, the reference) or the detached context vector (`Context`).
///
/// # Shapes
/// - `obs`: `[B, 3·F, H, W]`, `c`: `[B, E]` → `[B, D]`
pub fn cvae_condition(condition: CvaeCondition, obs: &Tensor<4>, c: &Tensor<2>) -> Tensor<2> {
    match condition {
        CvaeCondition::Pixels => {
            let [b, ch, h, w] = obs.dims();
            obs.clone().reshape([b, ch * h * w])
        }
        CvaeCondition::Context => c.clone().detach(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Spec §2.5: the official model's parameter counts, unused tensors excluded.
    #[test]
    fn reference_parameter_counts_equal_the_official_model() {
        let m = PolicyConfig::reference().init_model(&Device::flex()).unwrap();
        let p = m.param_counts();
        assert_eq!(p.obs_encoder, 4_007_548);
        assert_eq!(p.goal_encoder, 4_008_412);
        assert_eq!(p.projection, 327_936);
        assert_eq!(m.vision_encoder.compress_goal_enc.num_params(), 327_936);
        assert_eq!(p.transformer, 3_159_040);
        assert_eq!(p.unet, 3_849_538);
        assert_eq!(p.distance_head, 17_505);
        assert_eq!(p.states_head, 17_845);
        assert_eq!(p.total_without_states(), 15_697_915);
    }

    #[test]
    fn small_preset_is_cpu_sized() {
        let m = PolicyConfig::small().init_model(&Device::flex()).unwrap();
        let n = m.num_params();
        assert!((1_000_000..=2_000_000).contains(&n), "small preset has {n} parameters");
    }
}
