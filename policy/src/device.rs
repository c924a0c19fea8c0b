//! Device selection at the edge: a user-facing string (`flex`, `tch`, `tch-cuda:0`, `cuda:0`)
//! becomes a `burn::tensor::Device`. Only backends compiled in (cargo features) are accepted.

use burn::tensor::Device;

use crate::error::{PolicyError, Result};

/// A parsed device option.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceSpec {
    /// burn-flex, pure-Rust CPU (always available).
    Flex,
    /// LibTorch CPU (feature `tch`).
    Tch,
    /// LibTorch CUDA device `n` (feature `tch`).
    TchCuda(usize),
    /// burn-cuda (CubeCL) device `n` (feature `cuda`).
    Cuda(usize),
}

impl std::str::FromStr for DeviceSpec {
    type Err = PolicyError;
    fn from_str(s: &str) -> Result<Self> {
        let bad = |reason: &str| PolicyError::Device { spec: s.to_string(), reason: reason.to_string() };
        let index = |rest: Option<&str>| -> Result<usize> {
            match rest {
                None => Ok(0),
                Some(n) => n.parse().map_err(|_| bad("device index must be a number")),
            }
        };
        let (name, rest) = match s.split_once(':') {
            Some((n, r)) => (n, Some(r)),
            None => (s, None),
        };
        match name {
            "flex" | "cpu" if rest.is_none() => Ok(Self::Flex),
            "tch" if rest.is_none() => Ok(Self::Tch),
            "tch-cuda" => Ok(Self::TchCuda(index(rest)?)),
            "cuda" => Ok(Self::Cuda(index(rest)?)),
            _ => Err(bad("unknown device (expected flex, tch, tch-cuda[:N] or cuda[:N])")),
        }
    }
}

impl DeviceSpec {
    /// The plain (inference) device. Fails if the backend was not compiled in.
    pub fn device(self) -> Result<Device> {
        match self {
            Self::Flex => Ok(Device::flex()),
            #[cfg(feature = "tch")]
            Self::Tch => Ok(Device::libtorch()),
            #[cfg(feature = "tch")]
            Self::TchCuda(i) => Ok(Device::libtorch_cuda(i)),
            #[cfg(feature = "cuda")]
            Self::Cuda(i) => Ok(Device::cuda(i)),
            #[allow(unreachable_patterns)]
            other => Err(PolicyError::Device {
                spec: format!("{other:?}"),
                reason: "this build does not include that backend (rebuild with --features tch or cuda)".to_string(),
            }),
        }
    }

    /// How many data-parallel shards a training step is cut into by default
    /// ([`crate::train_step`]): on flex, one per core (at most 8): its kernels keep about one
    /// core busy each; on LibTorch and CUDA one, as their kernels parallelise themselves.
    pub fn default_train_shards(self) -> usize {
        match self {
            Self::Flex => std::thread::available_parallelism().map_or(1, |n| n.get()).clamp(1, 8),
            Self::Tch | Self::TchCuda(_) | Self::Cuda(_) => 1,
        }
    }

    /// The autodiff (training) device over the same backend.
    pub fn training_device(self) -> Result<Device> {
        Ok(self.device()?.autodiff())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_refuses() {
        assert_eq!("flex".parse::<DeviceSpec>().unwrap(), DeviceSpec::Flex);
        assert_eq!("cuda:1".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cuda(1));
        assert_eq!("tch-cuda".parse::<DeviceSpec>().unwrap(), DeviceSpec::TchCuda(0));
        assert!("gpu".parse::<DeviceSpec>().is_err());
        assert!("cuda:x".parse::<DeviceSpec>().is_err());
        assert!(DeviceSpec::Flex.device().is_ok());
        #[cfg(not(feature = "cuda"))]
        assert!(DeviceSpec::Cuda(0).device().is_err());
    }
}
