//! Parse a `--device` value into a burn [`Device`].
//!
//! Values: `flex` (the default pure-Rust CPU backend), `ndarray` (deprecated upstream, kept
//! selectable), `wgpu` (best adapter), `wgpu-cpu` (a CPU adapter such as Mesa's lavapipe),
//! `vulkan` (wgpu pinned to Vulkan/SPIR-V) and `cuda:N`. Backends not compiled in are refused
//! with the cargo feature that enables them; nothing here initializes a GPU.

use std::fmt;
use std::str::FromStr;

use burn::tensor::Device;

/// Errors from device selection.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// The string is not one of the known device names.
    #[error("unknown device '{0}': expected one of flex, ndarray, wgpu, wgpu-cpu, vulkan, cuda:N")]
    Unknown(String),
    /// `cuda:` was followed by something that is not an index.
    #[error("bad CUDA device '{0}': expected cuda:N with N a device index, e.g. cuda:0")]
    BadCudaIndex(String),
    /// The backend exists but this binary was built without it.
    #[error(
        "device '{spec}' needs the '{feature}' backend, which this build does not include: \
         rebuild with `--features {feature}`"
    )]
    NotCompiled {
        /// The device string as given.
        spec: String,
        /// The cargo feature to enable.
        feature: &'static str,
    },
}

/// A parsed device name, before any backend is touched.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceSpec {
    /// burn-flex, the default CPU backend.
    #[default]
    Flex,
    /// burn-ndarray (deprecated upstream).
    NdArray,
    /// wgpu with its default adapter choice (high-power GPU preferred).
    Wgpu,
    /// wgpu on a CPU adapter (e.g. lavapipe); useful to test GPU code paths without a GPU.
    WgpuCpu,
    /// wgpu pinned to Vulkan (SPIR-V shaders).
    Vulkan,
    /// CUDA device with the given index.
    Cuda(usize),
}

impl FromStr for DeviceSpec {
    type Err = DeviceError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let spec = match s.trim().to_ascii_lowercase().as_str() {
            "flex" | "cpu" => Self::Flex,
            "ndarray" => Self::NdArray,
            "wgpu" => Self::Wgpu,
            "wgpu-cpu" => Self::WgpuCpu,
            "vulkan" => Self::Vulkan,
            "cuda" => Self::Cuda(0),
            other => match other.strip_prefix("cuda:") {
                Some(index) => Self::Cuda(
                    index
                        .parse()
                        .map_err(|_| DeviceError::BadCudaIndex(s.to_string()))?,
                ),
                None => return Err(DeviceError::Unknown(s.to_string())),
            },
        };
        Ok(spec)
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Flex => f.write_str("flex"),
            Self::NdArray => f.write_str("ndarray"),
            Self::Wgpu => f.write_str("wgpu"),
            Self::WgpuCpu => f.write_str("wgpu-cpu"),
            Self::Vulkan => f.write_str("vulkan"),
            Self::Cuda(i) => write!(f, "cuda:{i}"),
        }
    }
}

impl DeviceSpec {
    /// The cargo feature of `oflow-core` (and the `oflow` binary) this backend needs.
    pub fn feature(&self) -> &'static str {
        match self {
            Self::Flex => "flex",
            Self::NdArray => "ndarray",
            Self::Wgpu | Self::WgpuCpu => "wgpu",
            Self::Vulkan => "vulkan",
            Self::Cuda(_) => "cuda",
        }
    }

    /// Whether this build can create the device.
    pub fn is_compiled(&self) -> bool {
        match self {
            Self::Flex => true,
            Self::NdArray => cfg!(feature = "ndarray"),
            Self::Wgpu | Self::WgpuCpu => cfg!(feature = "wgpu"),
            Self::Vulkan => cfg!(feature = "vulkan"),
            Self::Cuda(_) => cfg!(feature = "cuda"),
        }
    }

    /// Create the burn device. Lazy: GPU runtimes initialize on first use.
    pub fn to_device(&self) -> Result<Device, DeviceError> {
        if !self.is_compiled() {
            return Err(DeviceError::NotCompiled {
                spec: self.to_string(),
                feature: self.feature(),
            });
        }
        Ok(self.build())
    }

    #[allow(unreachable_code)] // Arms for backends compiled out end in `unreachable!`.
    fn build(&self) -> Device {
        match self {
            Self::Flex => Device::flex(),
            #[allow(deprecated)] // Kept selectable on purpose; see the module docs.
            Self::NdArray => {
                #[cfg(feature = "ndarray")]
                return Device::ndarray();
                unreachable!("checked by is_compiled")
            }
            Self::Wgpu => {
                #[cfg(feature = "wgpu")]
                return Device::wgpu(burn::tensor::DeviceKind::DefaultDevice);
                unreachable!("checked by is_compiled")
            }
            Self::WgpuCpu => {
                #[cfg(feature = "wgpu")]
                return Device::wgpu(burn::tensor::DeviceKind::Cpu);
                unreachable!("checked by is_compiled")
            }
            Self::Vulkan => {
                #[cfg(feature = "vulkan")]
                return Device::vulkan(burn::tensor::DeviceKind::DefaultDevice);
                unreachable!("checked by is_compiled")
            }
            Self::Cuda(_index) => {
                #[cfg(feature = "cuda")]
                return Device::cuda(*_index);
                unreachable!("checked by is_compiled")
            }
        }
    }
}

/// Parse and create a device in one call: `parse_device("cuda:1")`.
pub fn parse_device(s: &str) -> Result<Device, DeviceError> {
    s.parse::<DeviceSpec>()?.to_device()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Tensor;

    #[test]
    fn parses_every_name_and_round_trips_display() {
        for (text, spec) in [
            ("flex", DeviceSpec::Flex),
            ("ndarray", DeviceSpec::NdArray),
            ("wgpu", DeviceSpec::Wgpu),
            ("wgpu-cpu", DeviceSpec::WgpuCpu),
            ("vulkan", DeviceSpec::Vulkan),
            ("cuda:3", DeviceSpec::Cuda(3)),
        ] {
            let parsed: DeviceSpec = text.parse().unwrap();
            assert_eq!(parsed, spec);
            assert_eq!(parsed.to_string(), text);
        }
        assert_eq!("cuda".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cuda(0));
    }

    #[test]
    fn unknown_and_malformed_names_are_refused_by_name() {
        let err = "tpu".parse::<DeviceSpec>().unwrap_err().to_string();
        assert!(err.contains("'tpu'") && err.contains("cuda:N"), "{err}");
        let err = "cuda:x".parse::<DeviceSpec>().unwrap_err().to_string();
        assert!(err.contains("cuda:x"), "{err}");
    }

    #[test]
    fn missing_backend_names_the_feature() {
        #[cfg(not(feature = "cuda"))]
        {
            let err = parse_device("cuda:0").unwrap_err().to_string();
            assert!(err.contains("--features cuda"), "{err}");
        }
        #[cfg(not(feature = "vulkan"))]
        {
            let err = parse_device("vulkan").unwrap_err().to_string();
            assert!(err.contains("--features vulkan"), "{err}");
        }
    }

    #[test]
    fn cpu_backends_compute() {
        let mut specs = vec![DeviceSpec::Flex];
        if DeviceSpec::NdArray.is_compiled() {
            specs.push(DeviceSpec::NdArray);
        }
        for spec in specs {
            let device = spec.to_device().unwrap();
            let a = Tensor::<2>::from_floats([[1.0, 2.0], [3.0, 4.0]], &device);
            let sum: f32 = a.clone().matmul(a).sum().into_scalar();
            // [[7, 10], [15, 22]] sums to 54.
            assert_eq!(sum, 54.0, "{spec}");
        }
    }
}

/// One forward/backward step on wgpu's CPU adapter (Mesa lavapipe): exercises the GPU code
/// path without a GPU. Run by `cargo xtask test --wgpu`.
#[cfg(all(test, feature = "wgpu"))]
mod wgpu_tests {
    use super::*;
    use burn::tensor::Tensor;

    #[test]
    fn wgpu_cpu_matmul_and_backward() {
        let device = DeviceSpec::WgpuCpu.to_device().unwrap().autodiff();
        let a = Tensor::<2>::from_floats([[1.0, 2.0], [3.0, 4.0]], &device).require_grad();
        let loss = a.clone().matmul(a.clone()).sum();
        let grads = loss.backward();
        let grad = a.grad(&grads).unwrap();
        // Compared with the same gradient on the CPU backend.
        let cpu = Device::flex().autodiff();
        let b = Tensor::<2>::from_floats([[1.0, 2.0], [3.0, 4.0]], &cpu).require_grad();
        let cpu_grads = b.clone().matmul(b.clone()).sum().backward();
        let want = b.grad(&cpu_grads).unwrap();
        assert_eq!(
            grad.into_data().try_to_vec::<f32>().unwrap(),
            want.into_data().try_to_vec::<f32>().unwrap()
        );
    }
}
