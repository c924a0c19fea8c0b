//! The fixed sinusoidal positional encoding added to the transformer's tokens.
//!
//! The reference registers it as a buffer (`positional_encoding.pos_enc`, shape `[1, S, d]`), so it
//! is never trained. Here it is a plain tensor field: Burn treats a non-`Param` tensor as a
//! constant, which keeps it out of records (loading a record neither needs nor overwrites it) and
//! out of `num_params`.

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};

use crate::error::{PolicyError, Result};

/// `PE[p, 2i] = sin(p / 10000^(2i/d))`, `PE[p, 2i+1] = cos(p / 10000^(2i/d))`, precomputed for
/// `max_seq_len` positions (the reference's `PositionalEncoding`).
#[derive(Module, Debug)]
pub struct PositionalEncoding {
    /// The table, `[1, max_seq_len, d_model]`; a constant, not a parameter.
    pub pos_enc: Tensor<3>,
}

/// The table as host values, row-major `[max_seq_len, d_model]`.
///
/// Computed in f64 and rounded once, so the f32 values are the correctly rounded ones (the
/// reference computes in f32; the two agree to ~1e-7).
pub fn sinusoid_table(max_seq_len: usize, d_model: usize) -> Vec<f32> {
    let mut table = Vec::with_capacity(max_seq_len * d_model);
    for pos in 0..max_seq_len {
        for j in 0..d_model {
            let two_i = (j - j % 2) as f64;
            let angle = pos as f64 / 10000f64.powf(two_i / d_model as f64);
            table.push(if j % 2 == 0 { angle.sin() } else { angle.cos() } as f32);
        }
    }
    table
}

impl PositionalEncoding {
    /// Builds the table for `max_seq_len` positions of width `d_model` on `device`.
    pub fn new(max_seq_len: usize, d_model: usize, device: &Device) -> Self {
        let data = TensorData::new(sinusoid_table(max_seq_len, d_model), [1, max_seq_len, d_model]);
        Self { pos_enc: Tensor::from_data(data, device) }
    }

    /// Adds the encoding of positions `0..S` to the tokens.
    ///
    /// # Shapes
    ///
    /// - tokens: `[B, S, d_model]` with `S <= max_seq_len`
    /// - output: `[B, S, d_model]`
    pub fn forward(&self, tokens: Tensor<3>) -> Result<Tensor<3>> {
        let [_, max_len, d_model] = self.pos_enc.dims();
        let [_, seq, width] = tokens.dims();
        if seq > max_len || width != d_model {
            return Err(PolicyError::Shape {
                op: "PositionalEncoding::forward",
                expected: format!("[B, <= {max_len}, {d_model}]"),
                got: tokens.dims().to_vec(),
            });
        }
        let table = if seq == max_len { self.pos_enc.clone() } else { self.pos_enc.clone().narrow(1, 0, seq) };
        Ok(tokens + table)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // a panic in a test is its failure report
mod tests {
    use super::*;

    /// ddbm-vectors.md §8: `PositionalEncoding(256, max_seq_len=5)`, columns 0..4 and 254..256.
    #[test]
    fn matches_reference_vectors() {
        let want: [[f32; 6]; 5] = [
            [0.0, 1.0, 0.0, 1.0, 0.0, 1.0],
            [0.841471, 0.540302, 0.801962, 0.597375, 0.000107461, 1.0],
            [0.909297, -0.416147, 0.958144, -0.286285, 0.000214922, 1.0],
            [0.14112, -0.989992, 0.342782, -0.939415, 0.000322382, 1.0],
            [-0.756802, -0.653644, -0.548606, -0.836081, 0.000429843, 1.0],
        ];
        let pe = PositionalEncoding::new(5, 256, &Device::flex());
        let got = pe.pos_enc.try_to_vec_as::<f32>().unwrap();
        for (p, row) in want.iter().enumerate() {
            let cols = [0, 1, 2, 3, 254, 255];
            for (c, w) in cols.iter().zip(row) {
                let g = got[p * 256 + c];
                // 1e-5 relative; the tiny absolute term only serves the exact zeros at p = 0.
                assert!((g - w).abs() <= 1e-5 * w.abs() + 1e-9, "PE[{p},{c}] = {g}, want {w}");
            }
        }
    }

    #[test]
    fn is_not_a_parameter_and_survives_a_record_round_trip() {
        let dev = Device::flex();
        let pe = PositionalEncoding::new(5, 8, &dev);
        assert_eq!(pe.num_params(), 0);
        let bytes = pe.clone().into_record().into_bytes().unwrap();
        let rec = burn::store::ModuleRecord::from_bytes(bytes).unwrap();
        let loaded = PositionalEncoding::new(5, 8, &dev).try_load_record(rec).unwrap();
        let a = pe.pos_enc.try_to_vec_as::<f32>().unwrap();
        assert_eq!(a, loaded.pos_enc.try_to_vec_as::<f32>().unwrap());
    }

    #[test]
    fn adds_a_prefix_and_refuses_long_sequences() {
        let dev = Device::flex();
        let pe = PositionalEncoding::new(5, 4, &dev);
        let out = pe.forward(Tensor::zeros([2, 3, 4], &dev)).unwrap();
        let got = out.try_to_vec_as::<f32>().unwrap();
        assert_eq!(&got[12..24], &sinusoid_table(3, 4)[..]);
        assert!(pe.forward(Tensor::zeros([1, 6, 4], &dev)).is_err());
        assert!(pe.forward(Tensor::zeros([1, 5, 3], &dev)).is_err());
    }
}
