//! The two MLP heads on the context vector c: the temporal-distance regressor (`dist_pred_net`,
//! spec §2.2) and the rule prior's states head (`states_pred_net`, spec §2.3).
//!
//! Both are Linear(E → 64) → ReLU → Linear(64 → 16) → ReLU → Linear(16 → out). Torch's
//! `network` is an `nn.Sequential` with the ReLUs at the odd indices, so the mapping is
//!
//! | official (PyTorch)                         | ours (Burn)                            |
//! |--------------------------------------------|----------------------------------------|
//! | `{dist,states}_pred_net.network.0.{weight,bias}` | `network.0.{weight,bias}` (weight transposed) |
//! | `{dist,states}_pred_net.network.2.{weight,bias}` | `network.1.{weight,bias}` (weight transposed) |
//! | `{dist,states}_pred_net.network.4.{weight,bias}` | `network.2.{weight,bias}` (weight transposed) |
//!
//! (Burn's `Linear.weight` is `[in, out]`, torch's is `[out, in]`.)

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::{relu, softmax};
use burn::tensor::{Device, Tensor};

/// Hidden widths shared by both heads.
const HIDDEN: [usize; 2] = [64, 16];

/// The three Linear layers with ReLU between them.
fn mlp(input: usize, output: usize, device: &Device) -> Vec<Linear> {
    let widths = [input, HIDDEN[0], HIDDEN[1], output];
    widths.windows(2).map(|w| LinearConfig::new(w[0], w[1]).init(device)).collect()
}

fn first_device(network: &[Linear]) -> Device {
    network.first().map(|l| l.weight.val().device()).unwrap_or_default()
}

fn run_mlp(network: &[Linear], x: Tensor<2>) -> Tensor<2> {
    let last = network.len().saturating_sub(1);
    network.iter().enumerate().fold(x, |h, (i, layer)| {
        let h = layer.forward(h);
        if i < last { relu(h) } else { h }
    })
}

/// `DenseNetwork(E)`: predicts the temporal distance (in frames) between observation and goal.
#[derive(Module, Debug)]
pub struct DistanceHead {
    /// Linear(E→64), Linear(64→16), Linear(16→1).
    pub network: Vec<Linear>,
}

impl DistanceHead {
    /// A head for context vectors of width `encoding_size`, with PyTorch's default init bounds.
    pub fn init(encoding_size: usize, device: &Device) -> Self {
        Self { network: mlp(encoding_size, 1, device) }
    }

    /// Same as [`init`](Self::init).
    pub fn new(encoding_size: usize, device: &Device) -> Self {
        Self::init(encoding_size, device)
    }

    /// The device the weights live on.
    pub fn device(&self) -> Device {
        first_device(&self.network)
    }

    /// The predicted distance, one real number per row, as torch returns it (`[B, 1]`; the
    /// reference's loss squeezes it against the `[B]` labels). Use
    /// [`forward_flat`](Self::forward_flat) for `[B]`.
    ///
    /// # Shapes
    ///
    /// - `c`: `[B, E]` → `[B, 1]`
    pub fn forward(&self, c: Tensor<2>) -> Tensor<2> {
        run_mlp(&self.network, c)
    }

    /// [`forward`](Self::forward) without the trailing unit axis.
    ///
    /// # Shapes
    ///
    /// - `c`: `[B, E]` → `[B]`
    pub fn forward_flat(&self, c: Tensor<2>) -> Tensor<1> {
        self.forward(c).squeeze_dim(1)
    }
}

/// The states head's outputs.
#[derive(Debug, Clone)]
pub struct StatesOutput {
    /// Raw direction-class scores, `[B, class_num]` (what a cross-entropy loss wants).
    pub logits: Tensor<2>,
    /// `softmax(logits)` over the classes, `[B, class_num]`.
    pub probs: Tensor<2>,
    /// Predicted waypoints, `[B, len_traj_pred, 2]`.
    pub coords: Tensor<3>,
}

/// `StatesPredNet(E, class_num, len_traj_pred)`: direction class and a coarse trajectory, the
/// inputs of the rule-based prior (spec §4.2).
#[derive(Module, Debug)]
pub struct StatesHead {
    /// Linear(E→64), Linear(64→16), Linear(16→class_num + 2·len).
    pub network: Vec<Linear>,
    /// Number of direction classes (reference: 5).
    pub class_num: usize,
    /// Number of predicted waypoints (reference: 8).
    pub len_traj_pred: usize,
}

impl StatesHead {
    /// A head for context vectors of width `encoding_size`.
    pub fn init(encoding_size: usize, class_num: usize, len_traj_pred: usize, device: &Device) -> Self {
        Self { network: mlp(encoding_size, class_num + 2 * len_traj_pred, device), class_num, len_traj_pred }
    }

    /// Same as [`init`](Self::init).
    pub fn new(encoding_size: usize, class_num: usize, len_traj_pred: usize, device: &Device) -> Self {
        Self::init(encoding_size, class_num, len_traj_pred, device)
    }

    /// The device the weights live on.
    pub fn device(&self) -> Device {
        first_device(&self.network)
    }

    /// Class scores, class probabilities and waypoints: the first `class_num` outputs are the
    /// logits, the rest are `(x, y)` pairs in waypoint order (torch's `reshape(B, len, 2)`).
    ///
    /// # Shapes
    ///
    /// - `c`: `[B, E]` → logits/probs `[B, class_num]`, coords `[B, len_traj_pred, 2]`
    pub fn forward(&self, c: Tensor<2>) -> StatesOutput {
        let out = run_mlp(&self.network, c);
        let [b, _] = out.dims();
        let logits = out.clone().narrow(1, 0, self.class_num);
        let coords = out.narrow(1, self.class_num, 2 * self.len_traj_pred).reshape([b, self.len_traj_pred, 2]);
        StatesOutput { probs: softmax(logits.clone(), 1), logits, coords }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, TensorData, Tolerance};

    fn c(b: usize, device: &Device) -> Tensor<2> {
        Tensor::random([b, 256], Distribution::Normal(0.0, 1.0), device)
    }

    #[test]
    fn reference_param_counts() {
        let device = Device::flex();
        let dist = DistanceHead::init(256, &device);
        let states = StatesHead::init(256, 5, 8, &device);
        assert_eq!(dist.num_params(), 17_505);
        assert_eq!(states.num_params(), 17_845);
        // Official `network.{0,2,4}.weight` shapes (torch [out, in]): ours are the transposes.
        let torch = |last: usize| [[64, 256], [16, 64], [last, 16]];
        for (head, last) in [(&dist.network, 1), (&states.network, 21)] {
            for (layer, [o, i]) in head.iter().zip(torch(last)) {
                assert_eq!(layer.weight.dims(), [i, o]);
            }
        }
    }

    #[test]
    fn distance_shapes() {
        let device = Device::flex();
        let head = DistanceHead::init(256, &device);
        let x = c(3, &device);
        assert_eq!(head.forward(x.clone()).dims(), [3, 1]);
        let flat = head.forward_flat(x.clone());
        assert_eq!(flat.dims(), [3]);
        flat.into_data().assert_eq(&head.forward(x).reshape([3]).into_data(), true);
    }

    #[test]
    fn states_split_and_softmax() {
        let device = Device::flex();
        let head = StatesHead::init(256, 5, 8, &device);
        let x = c(4, &device);
        let out = head.forward(x.clone());
        assert_eq!(out.logits.dims(), [4, 5]);
        assert_eq!(out.probs.dims(), [4, 5]);
        assert_eq!(out.coords.dims(), [4, 8, 2]);
        out.probs
            .clone()
            .sum_dim(1)
            .into_data()
            .assert_approx_eq::<f32>(&TensorData::new(vec![1.0f32; 4], [4, 1]), Tolerance::absolute(1e-6));

        // The raw MLP output, laid out as [logits(5) | x0 y0 x1 y1 …].
        let raw = run_mlp(&head.network, x).into_data().iter::<f32>().collect::<Vec<_>>();
        let logits = out.logits.into_data().iter::<f32>().collect::<Vec<_>>();
        let coords = out.coords.into_data().iter::<f32>().collect::<Vec<_>>();
        for b in 0..4 {
            assert_eq!(&logits[b * 5..b * 5 + 5], &raw[b * 21..b * 21 + 5]);
            assert_eq!(&coords[b * 16..b * 16 + 16], &raw[b * 21 + 5..b * 21 + 21]);
        }
        let probs = out.probs.into_data().iter::<f32>().collect::<Vec<_>>();
        let row = &logits[0..5];
        let z: f32 = row.iter().map(|l| l.exp()).sum();
        for k in 0..5 {
            assert!((probs[k] - row[k].exp() / z).abs() < 1e-6);
        }
    }

    #[test]
    fn relu_sits_between_layers_only() {
        // With all-negative last-layer bias and zero weights the output must stay negative:
        // a ReLU after the last layer would clamp it to 0.
        let device = Device::flex();
        let mut head = DistanceHead::init(256, &device);
        let last = &mut head.network[2];
        last.weight = last.weight.clone().map(|w| w.zeros_like());
        last.bias = last.bias.clone().map(|b| b.map(|t| t.ones_like().neg()));
        let y = head.forward_flat(c(2, &device)).into_data().iter::<f32>().collect::<Vec<_>>();
        assert_eq!(y, [-1.0, -1.0]);
    }
}
