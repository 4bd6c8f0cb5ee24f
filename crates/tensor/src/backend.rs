//! [`BackendKind`]: the backends the workspace can run on, parsed from the
//! command line, and the devices they build.

use std::fmt;
use std::str::FromStr;

use burn::tensor::Device;

/// A burn backend the models can run on.
///
/// The default is [`BackendKind::Flex`], the fastest CPU backend on the
/// project's own training-step benchmark (see `docs/backends.md`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum BackendKind {
    /// burn's ndarray CPU backend (deprecated upstream in burn 0.22, kept
    /// as a reference implementation to check the others against).
    Ndarray,
    /// burn-flex, burn's native pure-Rust CPU backend.
    #[default]
    Flex,
    /// The wgpu GPU backend (cargo feature `wgpu`): Vulkan, Metal or DirectX 12, whichever the
    /// machine's drivers offer.
    #[cfg(feature = "wgpu")]
    Wgpu,
    /// burn's CUDA backend (cargo feature `cuda`): an NVIDIA GPU through its driver, the first
    /// one unless `CUDA_VISIBLE_DEVICES` says otherwise (as Slurm's `--gpus-per-task` sets it).
    #[cfg(feature = "cuda")]
    Cuda,
}

impl BackendKind {
    /// Every backend compiled into this build, in the order the command line
    /// lists them.
    pub const ALL: &'static [BackendKind] = &[
        BackendKind::Ndarray,
        BackendKind::Flex,
        #[cfg(feature = "wgpu")]
        BackendKind::Wgpu,
        #[cfg(feature = "cuda")]
        BackendKind::Cuda,
    ];

    /// The GPU backends and the cargo feature each needs, compiled in or not: a name from here
    /// that is not in [`ALL`](Self::ALL) gets a hint to rebuild, not "unknown".
    pub const GPU_FEATURES: &'static [(&'static str, &'static str)] =
        &[("wgpu", "lilad-tensor/wgpu"), ("cuda", "lilad-tensor/cuda")];

    /// The CPU backends (always compiled in).
    pub const CPU: &'static [BackendKind] = &[BackendKind::Ndarray, BackendKind::Flex];

    /// The names of every backend compiled into this build, comma-separated, in the order of
    /// [`ALL`](Self::ALL): what an error offers instead of a name it cannot take.
    pub fn names() -> String {
        BackendKind::ALL
            .iter()
            .map(|kind| kind.name())
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// The name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Ndarray => "ndarray",
            BackendKind::Flex => "flex",
            #[cfg(feature = "wgpu")]
            BackendKind::Wgpu => "wgpu",
            #[cfg(feature = "cuda")]
            BackendKind::Cuda => "cuda",
        }
    }

    /// A device for inference: tensors created on it record no graph.
    pub fn device(self) -> Device {
        match self {
            #[allow(deprecated)] // ndarray is kept on purpose, see the variant's docs.
            BackendKind::Ndarray => Device::ndarray(),
            BackendKind::Flex => Device::flex(),
            #[cfg(feature = "wgpu")]
            BackendKind::Wgpu => Device::wgpu(burn::tensor::DeviceKind::DefaultDevice),
            #[cfg(feature = "cuda")]
            BackendKind::Cuda => Device::cuda(0),
        }
    }

    /// A device for training: the same backend with first-order autodiff.
    pub fn autodiff_device(self) -> Device {
        self.device().autodiff()
    }

    /// A device whose backend generator is seeded with `seed`, for random tensors
    /// (`Tensor::random`) created on it.
    ///
    /// Depending on the backend the seed may be global to the process rather
    /// than scoped to the device, so another thread drawing from it changes
    /// what this one gets: model weights never come from it, they are drawn
    /// from the caller's seed on the host ([`crate::ParamInit`]).
    pub fn seeded_device(self, seed: u64, autodiff: bool) -> Device {
        let device = if autodiff {
            self.autodiff_device()
        } else {
            self.device()
        };
        device.seed(seed);
        device
    }
}

impl fmt::Display for BackendKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A backend name that is not one of [`BackendKind::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{}", describe(given))]
pub struct ParseBackendError {
    /// The name that was given.
    pub given: String,
}

fn describe(given: &str) -> String {
    let wanted = given.trim().to_ascii_lowercase();
    match BackendKind::GPU_FEATURES
        .iter()
        .find(|(name, _)| *name == wanted)
    {
        Some((name, feature)) => format!(
            "this build has no `{name}` backend (it has {}): build it with the cargo \
             feature `{feature}` (`--features {feature}`)",
            BackendKind::names()
        ),
        None => format!(
            "unknown backend `{given}`: expected one of {}",
            BackendKind::names()
        ),
    }
}

impl FromStr for BackendKind {
    type Err = ParseBackendError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let wanted = s.trim().to_ascii_lowercase();
        BackendKind::ALL
            .iter()
            .copied()
            .find(|kind| kind.name() == wanted)
            .ok_or_else(|| ParseBackendError {
                given: s.to_owned(),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for &kind in BackendKind::ALL {
            assert_eq!(kind.name().parse::<BackendKind>(), Ok(kind));
            assert_eq!(kind.to_string(), kind.name());
        }
        assert_eq!(" FLEX ".parse::<BackendKind>(), Ok(BackendKind::Flex));
    }

    #[test]
    fn unknown_name_lists_the_choices() {
        let err = "metal".parse::<BackendKind>().unwrap_err();
        let message = err.to_string();
        assert!(message.contains("unknown backend `metal`"), "{message}");
        assert!(message.contains("ndarray, flex"), "{message}");
    }

    #[test]
    fn gpu_backend_left_out_of_the_build_names_its_feature() {
        for &(name, feature) in BackendKind::GPU_FEATURES {
            match name.parse::<BackendKind>() {
                Ok(kind) => assert_eq!(kind.name(), name),
                Err(err) => {
                    let message = err.to_string();
                    assert!(
                        message.contains(&format!("no `{name}` backend")),
                        "{message}"
                    );
                    assert!(
                        message.contains(&format!("--features {feature}")),
                        "{message}"
                    );
                }
            }
        }
    }

    #[test]
    fn default_is_flex() {
        assert_eq!(BackendKind::default(), BackendKind::Flex);
    }

    #[test]
    fn autodiff_device_differentiates() {
        for &kind in BackendKind::CPU {
            assert!(!kind.device().is_autodiff());
            assert!(kind.autodiff_device().is_autodiff());
        }
    }
}
