//! What a run records of itself in `manifest.json`: the command, where the code came from, the
//! machine, every model (its configuration and cache entry) and every stage's wall time.

use std::path::{Path, PathBuf};

use serde::Serialize;

/// A run's manifest.
#[derive(Debug, Serialize)]
pub struct Manifest {
    /// The command as given.
    pub command: Vec<String>,
    /// The commit of the checkout the run came from (`unknown` outside one).
    pub commit: String,
    /// Whether that checkout had no uncommitted changes (`None` outside one).
    pub worktree_clean: Option<bool>,
    /// The version of `lilad-experiments`.
    pub version: String,
    /// The training profile.
    pub profile: String,
    /// The backend.
    pub backend: String,
    /// The seed given, if any.
    pub seed: Option<u64>,
    /// Training seeds.
    pub seeds: u64,
    /// Test tasks, where they were not each system's own.
    pub test_tasks: Option<u64>,
    /// The machine.
    pub machine: Machine,
    /// Every model, in the systems' order.
    pub models: Vec<ModelEntry>,
    /// Every stage, in the order it ended.
    pub stages: Vec<Stage>,
    /// The run's wall time.
    pub total_seconds: f64,
}

/// Where a run's code came from, as git tells of a checkout.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Provenance {
    /// `git rev-parse HEAD` (`unknown` outside a checkout).
    pub commit: String,
    /// `git status --porcelain` empty (`None` outside a checkout).
    pub worktree_clean: Option<bool>,
}

impl Default for Provenance {
    /// Not a checkout: `unknown`.
    fn default() -> Self {
        Self {
            commit: "unknown".into(),
            worktree_clean: None,
        }
    }
}

impl Provenance {
    /// The checkout at `dir`, read now; [`Provenance::default`] where git cannot tell.
    pub fn of_checkout(dir: &Path) -> Self {
        let git = |args: &[&str]| -> Option<String> {
            let out = std::process::Command::new("git")
                .args(args)
                .current_dir(dir)
                .output()
                .ok()?;
            out.status
                .success()
                .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
        };
        Self {
            commit: git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into()),
            worktree_clean: git(&["status", "--porcelain"]).map(|s| s.is_empty()),
        }
    }
}

/// The machine a run or a measurement ran on.
#[derive(Clone, Debug, Serialize)]
pub struct Machine {
    /// The CPU's model name (the architecture where `/proc/cpuinfo` has none).
    pub cpu: String,
    /// The threads the program may use.
    pub threads: usize,
    /// Memory, GiB.
    pub memory_gib: f64,
    /// The operating system.
    pub os: String,
    /// The widest vector instructions the CPU offers among those the matrix kernels use
    /// (`AVX-512`, `AVX2+FMA`, `SSE2` on x86-64; `NEON` on aarch64). On x86-64 it sets the
    /// products' peak, and two libraries on one CPU need not use the same.
    pub vector: String,
}

impl Machine {
    /// This machine.
    pub fn this() -> Self {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let cpu = cpu_model(&cpuinfo).unwrap_or_else(|| std::env::consts::ARCH.to_string());
        let meminfo = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
        let memory_kib: f64 = meminfo
            .lines()
            .find_map(|l| l.strip_prefix("MemTotal:"))
            .and_then(|r| r.trim().trim_end_matches("kB").trim().parse().ok())
            .unwrap_or(0.0);
        Self {
            cpu,
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            memory_gib: memory_kib / (1024.0 * 1024.0),
            os: std::env::consts::OS.to_string(),
            vector: vector_extension().to_owned(),
        }
    }

    /// The CPU and its vector instructions, as a report's heading names them.
    pub fn summary(&self) -> String {
        format!("{} ({})", self.cpu, self.vector)
    }
}

#[cfg(target_arch = "x86_64")]
fn vector_extension() -> &'static str {
    if is_x86_feature_detected!("avx512f") {
        "AVX-512"
    } else if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
        "AVX2+FMA"
    } else {
        "SSE2"
    }
}

#[cfg(target_arch = "aarch64")]
fn vector_extension() -> &'static str {
    "NEON"
}

#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
fn vector_extension() -> &'static str {
    "unknown"
}

/// The first `model name` of a `/proc/cpuinfo`.
pub fn cpu_model(cpuinfo: &str) -> Option<String> {
    cpuinfo
        .lines()
        .filter_map(|line| line.split_once(':'))
        .find(|(key, _)| key.trim() == "model name")
        .map(|(_, value)| value.trim().to_owned())
}

/// Wall time of one stage.
#[derive(Clone, Debug, Serialize)]
pub struct Stage {
    /// The system.
    pub system: String,
    /// The stage (`pool`, `train lilad`, `evaluate icl (seed 2)`).
    pub stage: String,
    /// Its wall time.
    pub seconds: f64,
}

/// A trained model's place in the cache.
#[derive(Clone, Debug, Serialize)]
pub struct ModelEntry {
    /// The system.
    pub system: String,
    /// The method.
    pub method: String,
    /// Which training seed, 1 for the first.
    pub seed: usize,
    /// The cache entry.
    pub dir: PathBuf,
    /// The hash of what determines the model, the entry's suffix.
    pub config_hash: String,
    /// The configuration.
    pub config: serde_json::Value,
    /// Whether this run found the model finished in the cache and loaded it.
    pub reused: bool,
    /// Wall time of the training run that finished the model (kept beside it, so a rerun
    /// that reuses the model still reports it; a resumed run counts only its own part).
    pub training_seconds: Option<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_model_is_the_first_model_name() {
        let cpuinfo = "processor\t: 0\nmodel name\t: AMD EPYC 7B13\nmodel name\t: other\n";
        assert_eq!(cpu_model(cpuinfo).as_deref(), Some("AMD EPYC 7B13"));
        assert_eq!(cpu_model("flags: avx2"), None);
    }
}
