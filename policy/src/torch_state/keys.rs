//! The official state dict's keys and what each one is here: a parameter of ours (with the
//! layout conversion between the two), the positional-encoding buffer, or one of the tensors the
//! official module registers but never uses (carried along so an export is complete).
//!
//! The key list is `official_keys.tsv` (the 651 tensors of `torch.save(model.state_dict())` for
//! the official NaviBridge, in its order; NoMaD's 645 are the same less `states_pred_net.*`).
//! The renaming is the one the module tree was built to make mechanical:
//!
//! | official | ours |
//! |---|---|
//! | `vision_encoder.{obs,goal}_encoder._conv_stem` … (efficientnet_pytorch's `_`-prefixed names) | the names without `_` |
//! | GroupNorm / LayerNorm `weight`, `bias` | `gamma`, `beta` |
//! | `self_attn.in_proj_weight` / `in_proj_bias` (packed q, k, v) | `self_attn.in_proj.weight` / `.bias` (the same packing) |
//! | `Linear.weight` `[out, in]` | `[in, out]` (Burn's layout) |
//! | UNet `Conv1d.weight` `[out, in, k]` | `[k, in, out]` (channels-last, taps first) |
//! | UNet `ConvTranspose1d.weight` `[in, out, k]` | `[k, in, out]` |
//! | UNet `blocks.N.block.{0,2}` (Conv1dBlock = conv, GroupNorm, Mish) | `blocks.N.{conv,norm}` |
//! | UNet `down_modules.S.{0,1,2}` (two ResBlocks, down-sampler) | `down_modules.S.{res.0,res.1,downsample}` |
//! | `diffusion_step_encoder.{1,3}` (around SinusoidalPosEmb, Mish) | `diffusion_step_encoder.{linear1,linear2}` |
//! | `final_conv.{0,1}` | `final_conv.{block,proj}` |
//! | `dist_pred_net` / `states_pred_net` `network.{0,2,4}` (ReLUs between) | `network.{0,1,2}` |
//! | `{obs,goal}_encoder._fc.*`, `sa_layer.*` (never called), `positional_encoding.pos_enc` (buffer) | none: kept aside |

/// Which official network a state dict belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OfficialModel {
    /// NaviBridger's `NaviBridge` (651 tensors).
    NaviBridge,
    /// NoMaD's `NoMaD` (645 tensors: no `states_pred_net`).
    Nomad,
}

/// How an official tensor's element order maps onto ours.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// Same shape and order.
    Same,
    /// A `Linear` weight: torch `[out, in]`, ours `[in, out]`.
    Transposed,
    /// A UNet `Conv1d` weight: torch `[out, in, k]`, ours `[k, in, out]`.
    ConvTapsFirst,
    /// A UNet `ConvTranspose1d` weight: torch `[in, out, k]`, ours `[k, in, out]`.
    ConvTransposeTapsFirst,
}

impl Layout {
    /// The permutation that takes a torch-layout tensor to ours (`ours.dim(i) = torch.dim(perm[i])`).
    fn to_ours(self, rank: usize) -> Vec<usize> {
        match self {
            Layout::Same => (0..rank).collect(),
            Layout::Transposed => vec![1, 0],
            Layout::ConvTapsFirst => vec![2, 1, 0],
            Layout::ConvTransposeTapsFirst => vec![2, 0, 1],
        }
    }

    /// The inverse permutation (ours → torch).
    fn to_torch(self, rank: usize) -> Vec<usize> {
        let p = self.to_ours(rank);
        let mut inv = vec![0; p.len()];
        for (i, &j) in p.iter().enumerate() {
            inv[j] = i;
        }
        inv
    }

    /// The rank this layout applies to (`None`: any).
    pub fn rank(self) -> Option<usize> {
        match self {
            Layout::Same => None,
            Layout::Transposed => Some(2),
            Layout::ConvTapsFirst | Layout::ConvTransposeTapsFirst => Some(3),
        }
    }

    /// Our shape for a torch shape.
    pub fn our_shape(self, torch_shape: &[usize]) -> Vec<usize> {
        self.to_ours(torch_shape.len()).iter().map(|&i| torch_shape[i]).collect()
    }

    /// The torch shape of one of our parameters of shape `ours` (`None`: wrong rank).
    pub fn torch_shape(self, ours: &[usize]) -> Option<Vec<usize>> {
        if self.rank().is_some_and(|r| r != ours.len()) {
            return None;
        }
        Some(self.to_torch(ours.len()).iter().map(|&i| ours[i]).collect())
    }

    /// Torch-layout data (row-major in `torch_shape`) reordered into ours.
    pub fn torch_to_ours(self, data: &[f32], torch_shape: &[usize]) -> Vec<f32> {
        permute(data, torch_shape, &self.to_ours(torch_shape.len()))
    }

    /// Our data (row-major in `our_shape`) reordered into torch's layout.
    pub fn ours_to_torch(self, data: &[f32], our_shape: &[usize]) -> Vec<f32> {
        permute(data, our_shape, &self.to_torch(our_shape.len()))
    }
}

/// Row-major `data` of `shape` with its axes permuted (`out.dim(i) = shape[perm[i]]`).
fn permute(data: &[f32], shape: &[usize], perm: &[usize]) -> Vec<f32> {
    if perm.iter().enumerate().all(|(i, &p)| i == p) {
        return data.to_vec();
    }
    let rank = shape.len();
    let mut strides = vec![1usize; rank];
    for i in (0..rank.saturating_sub(1)).rev() {
        strides[i] = strides[i + 1] * shape[i + 1];
    }
    let out_shape: Vec<usize> = perm.iter().map(|&p| shape[p]).collect();
    let out_strides: Vec<usize> = perm.iter().map(|&p| strides[p]).collect();
    let mut out = Vec::with_capacity(data.len());
    let mut index = vec![0usize; rank];
    for _ in 0..data.len() {
        out.push(data[index.iter().zip(&out_strides).map(|(i, s)| i * s).sum::<usize>()]);
        for axis in (0..rank).rev() {
            index[axis] += 1;
            if index[axis] < out_shape[axis] {
                break;
            }
            index[axis] = 0;
        }
    }
    out
}

/// What one official key is here.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Role {
    /// One of our parameters: its dotted path (enum variants left out) and the layout change.
    Param {
        /// Our parameter path, e.g. `noise_pred_net.final_conv.proj.weight`.
        path: String,
        /// How the elements are reordered.
        layout: Layout,
    },
    /// `vision_encoder.positional_encoding.pos_enc`: the sinusoid table we compute.
    PositionalEncoding,
    /// Registered by the official module but never used in its forward.
    Unused,
}

/// One entry of the official state dict.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OfficialKey {
    /// The key as `state_dict()` names it.
    pub key: String,
    /// Its torch shape.
    pub shape: Vec<usize>,
    /// What it is here.
    pub role: Role,
}

/// Every key of `model`'s official state dict, in the order `state_dict()` lists them.
pub fn official_keys(model: OfficialModel) -> Vec<OfficialKey> {
    include_str!("official_keys.tsv")
        .lines()
        .skip(2)
        .filter(|l| !l.is_empty())
        .filter_map(|line| {
            let mut cols = line.split('\t');
            let key = cols.next()?.to_string();
            let shape: Vec<usize> = cols.next()?.split('x').map(|d| d.parse().unwrap_or(0)).collect();
            if model == OfficialModel::Nomad && key.starts_with("states_pred_net.") {
                return None;
            }
            let role = role_of(&key, &shape);
            Some(OfficialKey { key, shape, role })
        })
        .collect()
}

/// The role of an official key (a key outside the official tree is `Unused` only if it is one
/// of the dead tensors; anything else maps or is refused by the importer, which checks keys
/// against [`official_keys`] first).
fn role_of(key: &str, shape: &[usize]) -> Role {
    if key == "vision_encoder.positional_encoding.pos_enc" {
        return Role::PositionalEncoding;
    }
    if key.starts_with("vision_encoder.sa_layer.") || key.contains("_encoder._fc.") {
        return Role::Unused;
    }
    let (path, layout) = match key.split_once('.') {
        Some(("vision_encoder", rest)) => encoder_param(rest, shape),
        Some(("noise_pred_net", rest)) => unet_param(rest, shape),
        Some((head @ ("dist_pred_net" | "states_pred_net"), rest)) => head_param(head, rest),
        _ => (key.to_string(), Layout::Same),
    };
    Role::Param { path, layout }
}

/// `gamma` / `beta` for a norm's `weight` / `bias`.
fn norm_leaf(leaf: &str) -> &str {
    match leaf {
        "weight" => "gamma",
        "bias" => "beta",
        other => other,
    }
}

fn linear_layout(leaf: &str, shape: &[usize]) -> Layout {
    if leaf == "weight" && shape.len() == 2 { Layout::Transposed } else { Layout::Same }
}

fn encoder_param(rest: &str, shape: &[usize]) -> (String, Layout) {
    let parts: Vec<&str> = rest.split('.').collect();
    let (leaf, inner) = parts.split_last().unwrap_or((&"", &[]));
    let mut out = vec!["vision_encoder".to_string()];
    match parts.first().copied() {
        Some("obs_encoder" | "goal_encoder") => {
            // efficientnet_pytorch prefixes its module names with `_`; its norms are `_bn*`.
            for p in inner {
                out.push(p.trim_start_matches('_').to_string());
            }
            let norm = inner.last().is_some_and(|p| p.starts_with("_bn"));
            out.push(if norm { norm_leaf(leaf) } else { leaf }.to_string());
            (out.join("."), Layout::Same)
        }
        _ => {
            out.extend(inner.iter().map(|p| p.to_string()));
            let norm = inner.last().is_some_and(|p| p.starts_with("norm"));
            match *leaf {
                "in_proj_weight" => {
                    out.push("in_proj.weight".into());
                    return (out.join("."), Layout::Transposed);
                }
                "in_proj_bias" => out.push("in_proj.bias".into()),
                leaf if norm => out.push(norm_leaf(leaf).into()),
                leaf => out.push(leaf.into()),
            }
            (out.join("."), linear_layout(leaf, shape))
        }
    }
}

fn unet_param(rest: &str, shape: &[usize]) -> (String, Layout) {
    let parts: Vec<&str> = rest.split('.').collect();
    let mut out: Vec<String> = vec!["noise_pred_net".into()];
    let mut upsample = false;
    let mut norm = false;
    let mut i = 0;
    while i < parts.len() {
        let p = parts[i];
        let next = parts.get(i + 1).copied();
        match (p, next) {
            ("diffusion_step_encoder", Some(n)) => {
                out.push(format!("{p}.{}", if n == "1" { "linear1" } else { "linear2" }));
                i += 2;
            }
            ("down_modules" | "up_modules", Some(stage)) => {
                let child = match parts.get(i + 2).copied() {
                    Some("2") if p == "down_modules" => "downsample".to_string(),
                    Some("2") => {
                        upsample = true;
                        "upsample".to_string()
                    }
                    Some(j) => format!("res.{j}"),
                    None => String::new(),
                };
                out.push(format!("{p}.{stage}.{child}"));
                i += 3;
            }
            ("final_conv", Some("0")) => {
                out.push("final_conv.block".into());
                i += 2;
            }
            ("final_conv", Some(_)) => {
                out.push("final_conv.proj".into());
                i += 2;
            }
            ("block", Some("0")) => {
                out.push("conv".into());
                i += 2;
            }
            ("block", Some(_)) => {
                out.push("norm".into());
                norm = true;
                i += 2;
            }
            ("cond_encoder", Some(_)) => {
                out.push("cond_encoder".into());
                i += 2;
            }
            (leaf, None) if norm => {
                out.push(norm_leaf(leaf).into());
                i += 1;
            }
            _ => {
                out.push(p.to_string());
                i += 1;
            }
        }
    }
    let layout = match shape.len() {
        2 => Layout::Transposed,
        3 if upsample => Layout::ConvTransposeTapsFirst,
        3 => Layout::ConvTapsFirst,
        _ => Layout::Same,
    };
    (out.join("."), layout)
}

fn head_param(head: &str, rest: &str) -> (String, Layout) {
    // `network.{0,2,4}.{weight,bias}`: the Linears of an nn.Sequential with ReLUs between.
    let mut parts = rest.split('.');
    let (net, index, leaf) = (parts.next(), parts.next(), parts.next());
    let ours = index.and_then(|i| i.parse::<usize>().ok()).map(|i| i / 2);
    match (net, ours, leaf) {
        (Some("network"), Some(i), Some(leaf)) => {
            let layout = if leaf == "weight" { Layout::Transposed } else { Layout::Same };
            (format!("{head}.network.{i}.{leaf}"), layout)
        }
        _ => (format!("{head}.{rest}"), Layout::Same),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_lists_have_the_official_counts() {
        let nb = official_keys(OfficialModel::NaviBridge);
        assert_eq!(nb.len(), 651);
        assert_eq!(official_keys(OfficialModel::Nomad).len(), 645);
        let count = |f: fn(&Role) -> bool| nb.iter().filter(|k| f(&k.role)).count();
        assert_eq!(count(|r| matches!(r, Role::Unused)), 16, "2 × _fc weight and bias + 12 sa_layer tensors");
        assert_eq!(count(|r| matches!(r, Role::PositionalEncoding)), 1);
        assert_eq!(count(|r| matches!(r, Role::Param { .. })), 634, "474 encoder + 148 UNet + 6 + 6 heads");
    }

    #[test]
    fn permutations_invert() {
        let shape = [3usize, 4, 5];
        let data: Vec<f32> = (0..60).map(|i| i as f32).collect();
        for layout in [Layout::Same, Layout::ConvTapsFirst, Layout::ConvTransposeTapsFirst] {
            let ours = layout.torch_to_ours(&data, &shape);
            let our_shape = layout.our_shape(&shape);
            assert_eq!(layout.ours_to_torch(&ours, &our_shape), data, "{layout:?}");
        }
        // torch [o=3, i=4, k=5] → ours [k, i, o]: ours[k][i][o] = torch[o][i][k].
        let ours = Layout::ConvTapsFirst.torch_to_ours(&data, &shape);
        assert_eq!(ours[(2 * 4 + 1) * 3 + 2], data[(2 * 4 + 1) * 5 + 2]);
        // torch [o=3, i=4] → ours [i, o]: ours[i=2][o=1] = torch[o=1][i=2].
        let t = Layout::Transposed.torch_to_ours(&data[..12], &[3, 4]);
        assert_eq!(t[2 * 3 + 1], data[4 + 2]);
    }
}
