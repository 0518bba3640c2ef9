//! `escape export onnx`: the served policy and its action mask as two ONNX models, for a
//! robot that runs them itself (ONNX Runtime, TensorRT, a vendor NPU toolchain) with no
//! server in between (docs/ONROBOT.md). Both are written from the same state `escape serve`
//! answers from — the checkpoint, its network config, the mask table of the config in
//! effect — so what the robot computes is what the server would have answered.

use crate::{SafetyArgs, ServeMode, Server};
use anyhow::{Context, Result};
use escape_config::Config;
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug, Clone)]
pub struct ExportArgs {
    /// Actor weights to export (an `actor.weights` file or a run folder that holds one;
    /// its `config.toml` names the network). Default: the shipped checkpoint embedded in the
    /// binary, the one `escape serve` answers with.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Where the policy model goes (inputs lidar, target, mask; outputs logits,
    /// probabilities).
    #[arg(long, default_value = "policy.onnx")]
    pub out: PathBuf,
    /// Where the mask model goes (input ranges in metres; output mask). Default: beside
    /// --out, named `mask.onnx`.
    #[arg(long)]
    pub mask_out: Option<PathBuf>,
    /// Method the weights were trained with, when there is no config.toml beside them.
    #[arg(long, default_value = "ours")]
    pub method: escape_policy::Method,
}

/// What was written.
#[derive(Debug)]
pub struct Exported {
    pub policy: PathBuf,
    pub mask: PathBuf,
    pub policy_bytes: usize,
    pub mask_bytes: usize,
    pub weights_version: u64,
}

impl std::fmt::Display for Exported {
    /// What `escape export onnx` prints: the two files, the weights version and the sizes.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: the policy, weights version {} ({} bytes)\n{}: the action mask ({} bytes)",
            self.policy.display(),
            self.weights_version,
            self.policy_bytes,
            self.mask.display(),
            self.mask_bytes
        )
    }
}

fn json_list(v: impl Iterator<Item = f32>) -> String {
    let items: Vec<String> = v.map(|x| format!("{x}")).collect();
    format!("[{}]", items.join(","))
}

impl Server {
    /// The model's metadata: what a consumer checks before it trusts the file (the config
    /// hash, the robot, the lidar, the action table, the version) and the preprocessing
    /// contract in a line each (docs/ONROBOT.md has it in full).
    pub fn onnx_metadata(&self) -> Vec<(String, String)> {
        let sim = &self.spec.config;
        let acts = self.spec.actions.actions();
        let unknown = self.unknown_range();
        let kv = |k: &str, v: String| (format!("escape.{k}"), v);
        vec![
            kv("format", "1".into()),
            kv("config_hash", format!("{:016x}", escape_policy::config_hash(&self.config, &self.shape))),
            kv("weights_version", self.version().to_string()),
            kv("checkpoint", self.path.display().to_string()),
            kv("masking", self.config.masking.to_string()),
            kv(
                "robot",
                format!(
                    "{{\"length\":{},\"width\":{},\"v_max\":{},\"w_max\":{},\"footprint\":\"{}\"}}",
                    sim.robot.length,
                    sim.robot.width,
                    sim.robot.v_max,
                    sim.robot.w_max,
                    escape_sim::Footprint::from_config(&sim.robot).describe()
                ),
            ),
            kv(
                "lidar",
                format!(
                    "{{\"beams\":{},\"range_min\":{},\"range_max\":{},\"field_of_view_deg\":360,\"beam0\":\"ahead\",\"order\":\"counter-clockwise\"}}",
                    sim.lidar.beams, sim.lidar.range_min, sim.lidar.range_max
                ),
            ),
            kv("distance_scale", sim.observation.distance_scale.to_string()),
            kv("action_angular_z", json_list(acts.iter().map(|a| a.w))),
            kv("action_linear_x", json_list(acts.iter().map(|a| a.v))),
            kv("duration_s", self.spec.actions.dt().to_string()),
            kv("substeps", self.spec.mask_table.substeps().to_string()),
            kv("mask_margin_m", sim.mask.margin.to_string()),
            kv("mask_unknown_m", unknown.to_string()),
            kv("mask_median", sim.mask.median.to_string()),
            kv("mask_noise_k", sim.mask.noise_k.to_string()),
            kv("lidar_noise", {
                let n = sim.lidar.noise();
                format!(
                    "{{\"profile\":\"{}\",\"sigma\":{},\"sigma_near\":{},\"near_range\":{},\"sigma_rel\":{}}}",
                    sim.lidar.profile.as_str(),
                    n.sigma,
                    n.sigma_near,
                    n.near_range,
                    n.sigma_rel
                )
            }),
            kv(
                "mask_dynamic",
                format!(
                    "{}: mask.onnx is the ideal base's table (each speed reached at once); escape serve \
                     sweeps the base's ramp and stop when this is true (docs/SERVING.md)",
                    sim.mask.dynamic
                ),
            ),
            kv("sampling_temperature", self.temperature.to_string()),
            kv(
                "preprocessing",
                "lidar = ranges resampled to the policy's beams (beam 0 ahead, counter-clockwise, nearest \
                 return per beam; +inf = no return = range_max, -inf = 0, NaN and out-of-range readings \
                 dropped), divided by range_max; target = (d / distance_scale, cos b, sin b, cos h, sin h) \
                 of the target in the robot frame; mask = mask.onnx of the mask's reading of the scan \
                 (unseen beams at mask_unknown_m); docs/ONROBOT.md"
                    .into(),
            ),
        ]
    }

    /// Metres the mask assumes for a beam with no reading near it (`escape serve` reads
    /// unseen sectors as an obstacle just outside the robot's turning circle).
    pub fn unknown_range(&self) -> f32 {
        escape_sim::sensing::unknown_range(&self.spec.config)
    }

    /// The policy and the mask as ONNX models (their bytes).
    pub fn onnx_models(&self) -> Result<(Vec<u8>, Vec<u8>)> {
        let meta = self.onnx_metadata();
        let loaded = std::sync::Arc::clone(&self.loaded.read().unwrap_or_else(|p| p.into_inner()));
        let policy = loaded.policy.onnx(loaded.version, &meta)?.to_bytes();
        let t = &self.spec.mask_table;
        let mask =
            escape_policy::onnx::mask_model(t.thresholds(), t.actions(), t.substeps(), t.beams(), &meta)
                .to_bytes();
        Ok((policy, mask))
    }
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    escape_sim::files::write_atomic(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// `escape export onnx`.
pub fn export_onnx(args: &ExportArgs, config: &Config) -> Result<Exported> {
    let mask_path = args.mask_out.clone().unwrap_or_else(|| args.out.with_file_name("mask.onnx"));
    if mask_path == args.out {
        anyhow::bail!("--mask-out {}: the same file as --out", mask_path.display());
    }
    let server = Server::with_mode(
        config,
        args.method,
        args.checkpoint.as_deref(),
        ServeMode::Sample,
        crate::DEFAULT_TEMPERATURE,
        SafetyArgs::default(),
    )?;
    let (policy, mask) = server.onnx_models()?;
    write(&args.out, &policy)?;
    write(&mask_path, &mask)?;
    Ok(Exported {
        policy: args.out.clone(),
        mask: mask_path,
        policy_bytes: policy.len(),
        mask_bytes: mask.len(),
        weights_version: server.version(),
    })
}
