//! Byte formats: actor weights (what the learner broadcasts and `serve` loads) and full
//! learner checkpoints (weights, optimiser states, counters, config), both versioned and
//! stamped with the config hash, so that a part built from another config refuses them
//! with a clear error instead of loading garbage.
//!
//! Weights: `b"ESCW"`, format version (u32 LE), config hash (u64 LE), weights version
//! (u64 LE: the learner's update count), then burn's record bytes.
//!
//! Checkpoint: `b"ESCK"`, format version (u32 LE), config hash (u64 LE), then named
//! sections, each `name length (u16 LE), name, data length (u64 LE), data`.
//!
//! Format 2 (this build writes it) ends both with the CRC32C (u32 LE) of every byte before
//! it: a file or a broadcast corrupted on the way is refused ("corrupt: ... checksum"),
//! never loaded. Format 1 (round 1's files) had no checksum and is refused, with the
//! command that upgrades a file in place (`scripts/weights-add-checksum.py`: the same bytes
//! with the version raised and the checksum appended); the checkpoints in the repository
//! were upgraded with it.

use crate::config::{ObservationShape, PolicyConfig, config_hash};
use crate::network::PolicyNet;
use crate::sac::{Critics, Sac, Temperature};
use burn::module::Module;
use burn::optim::AdamConfig;
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device};
use std::collections::BTreeMap;
use std::path::Path;

pub const WEIGHTS_MAGIC: &[u8; 4] = b"ESCW";
pub const CHECKPOINT_MAGIC: &[u8; 4] = b"ESCK";
/// A PPO learner's checkpoint (`escape train --method ppo`): the same layout as [`CHECKPOINT_MAGIC`]'s
/// with sections `config`, `shape`, `actor`, `critic`, `actor_opt`, `critic_opt`, `counters`.
pub const PPO_CHECKPOINT_MAGIC: &[u8; 4] = b"ESCP";
pub const FORMAT_VERSION: u32 = 2;

/// Why bytes were refused.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("not escape {what} (magic {found:?})")]
    BadMagic { what: &'static str, found: Vec<u8> },
    #[error("format version {0} is not supported (this build reads version {FORMAT_VERSION})")]
    Version(u32),
    #[error(
        "{what} of format 1 carry no checksum, so damage to them could not be seen: refusing to load \
         them; `python3 scripts/weights-add-checksum.py FILE` re-encodes a file as format {FORMAT_VERSION}"
    )]
    NoChecksum { what: &'static str },
    #[error(
        "corrupt {what}: the CRC32C of its bytes is {computed:08x}, the file says {stored:08x}; refusing to load it"
    )]
    Corrupt { what: &'static str, computed: u32, stored: u32 },
    #[error("{path}: {source}")]
    InFile { path: String, source: Box<WeightsError> },
    #[error(
        "made for a different network config (hash {found:016x}, this config is {expected:016x}): \
         check [policy] (d_model, layers, heads, d_ff, hidden, mask_input) and the lidar beams / action count"
    )]
    ConfigMismatch { expected: u64, found: u64 },
    #[error("truncated: {0}")]
    Truncated(&'static str),
    #[error("checkpoint section `{0}` is missing")]
    Missing(String),
    #[error("the weights do not fit the network: {0}")]
    Record(String),
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("checkpoint config: {0}")]
    Config(String),
    #[error(
        "{count} parameters of the {what} are NaN or infinite: refusing to load them (a diverged learner)"
    )]
    NonFinite { what: &'static str, count: usize },
    #[error("the weights are finite but unusable, refusing to serve them: {why}")]
    Unusable { why: crate::errors::ProbeError },
}

pub(crate) fn record_bytes<M: Module>(m: &M) -> Result<Vec<u8>, WeightsError> {
    let bytes = m.clone().into_record().into_bytes().map_err(|e| WeightsError::Record(format!("{e:?}")))?;
    Ok(bytes.to_vec())
}

pub(crate) fn load<M: Module>(m: M, data: &[u8]) -> Result<M, WeightsError> {
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(data.to_vec()))
        .map_err(|e| WeightsError::Record(format!("{e:?}")))?;
    m.try_load_record(record).map_err(|e| WeightsError::Record(format!("{e:?}")))
}

/// The little-endian u32 at `at` of `bytes`, or `Truncated(what)`.
fn le_u32(bytes: &[u8], at: usize, what: &'static str) -> Result<u32, WeightsError> {
    bytes
        .get(at..)
        .and_then(|b| b.first_chunk::<4>())
        .map(|b| u32::from_le_bytes(*b))
        .ok_or(WeightsError::Truncated(what))
}

/// The little-endian u64 at `at` of `bytes`, or `Truncated(what)`.
fn le_u64(bytes: &[u8], at: usize, what: &'static str) -> Result<u64, WeightsError> {
    bytes
        .get(at..)
        .and_then(|b| b.first_chunk::<8>())
        .map(|b| u64::from_le_bytes(*b))
        .ok_or(WeightsError::Truncated(what))
}

pub(crate) fn header(magic: &[u8; 4], hash: u64) -> Vec<u8> {
    let mut v = Vec::with_capacity(16);
    v.extend_from_slice(magic);
    v.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    v.extend_from_slice(&hash.to_le_bytes());
    v
}

/// Appends the CRC32C of everything in `v` (format 2's trailer).
pub(crate) fn seal(mut v: Vec<u8>) -> Vec<u8> {
    let crc = crc32c::crc32c(&v);
    v.extend_from_slice(&crc.to_le_bytes());
    v
}

/// Checks magic, version, checksum (format 2) and hash; returns the rest (without the
/// checksum).
pub(crate) fn check_header<'a>(
    bytes: &'a [u8],
    magic: &[u8; 4],
    what: &'static str,
    expected: u64,
) -> Result<&'a [u8], WeightsError> {
    if bytes.len() < 16 {
        return Err(WeightsError::Truncated("header"));
    }
    if &bytes[..4] != magic {
        return Err(WeightsError::BadMagic { what, found: bytes[..4].to_vec() });
    }
    let version = le_u32(bytes, 4, "format version")?;
    let bytes = match version {
        1 => return Err(WeightsError::NoChecksum { what }),
        FORMAT_VERSION => {
            if bytes.len() < 20 {
                return Err(WeightsError::Truncated("checksum"));
            }
            let (body, tail) = bytes.split_at(bytes.len() - 4);
            let stored = le_u32(tail, 0, "checksum")?;
            let computed = crc32c::crc32c(body);
            if computed != stored {
                return Err(WeightsError::Corrupt { what, computed, stored });
            }
            body
        }
        v => return Err(WeightsError::Version(v)),
    };
    let found = le_u64(bytes, 8, "config hash")?;
    if found != expected {
        return Err(WeightsError::ConfigMismatch { expected, found });
    }
    Ok(&bytes[16..])
}

/// Encodes the actor's weights, stamped with `version`.
pub fn encode_actor(
    actor: &PolicyNet,
    config: &PolicyConfig,
    shape: &ObservationShape,
    version: u64,
) -> Result<Vec<u8>, WeightsError> {
    let mut v = header(WEIGHTS_MAGIC, config_hash(config, shape));
    v.extend_from_slice(&version.to_le_bytes());
    v.extend(record_bytes(actor)?);
    Ok(seal(v))
}

/// Decodes actor weights for a network of `config` and `shape`: (actor, weights version).
pub fn decode_actor(
    bytes: &[u8],
    config: &PolicyConfig,
    shape: &ObservationShape,
    device: &Device,
) -> Result<(PolicyNet, u64), WeightsError> {
    let rest = check_header(bytes, WEIGHTS_MAGIC, "weights", config_hash(config, shape))?;
    let version = le_u64(rest, 0, "weights version")?;
    let actor = load(PolicyNet::new(config, shape, device), &rest[8..])?;
    match crate::sac::non_finite(&actor) {
        0 => Ok((actor, version)),
        count => Err(WeightsError::NonFinite { what: "actor weights", count }),
    }
}

/// The parameter-by-parameter mean of the actor weights `files`, all of one network
/// (`config`, `shape`): stochastic weight averaging (Izmailov et al., 2018) over copies of
/// one run, which lands in the middle of the region the copies wander through instead of at
/// one end of it. Stamped with the highest input version (a server holding any of them
/// takes the mean as newer only if it is). An empty list, or any file that does not decode,
/// is an error naming it.
pub fn average_actors(
    files: &[(&str, &[u8])],
    config: &PolicyConfig,
    shape: &ObservationShape,
) -> Result<Vec<u8>, WeightsError> {
    let device = Device::flex();
    let mut mean: Option<PolicyNet> = None;
    let mut version = 0;
    for (k, (name, bytes)) in files.iter().enumerate() {
        let (actor, v) = decode_actor(bytes, config, shape, &device)
            .map_err(|e| WeightsError::Record(format!("{name}: {e}")))?;
        version = version.max(v);
        // The running mean: mean_k = mean_(k-1) + (x_k - mean_(k-1)) / k.
        mean = Some(match mean {
            None => actor,
            Some(m) => crate::sac::polyak(m, &actor, 1.0 / (k + 1) as f32),
        });
    }
    let mean = mean.ok_or_else(|| WeightsError::Record("no weights files to average".into()))?;
    encode_actor(&mean, config, shape, version)
}

/// Extra counters a checkpoint carries besides the learner's own.
pub type Counters = BTreeMap<String, u64>;

/// Encodes the whole learner, with `counters` (environment steps, ...).
/// Appends one named section (`name length (u16 LE), name, data length (u64 LE), data`).
pub(crate) fn push_section(out: &mut Vec<u8>, name: &str, data: &[u8]) {
    out.extend_from_slice(&(name.len() as u16).to_le_bytes());
    out.extend_from_slice(name.as_bytes());
    out.extend_from_slice(&(data.len() as u64).to_le_bytes());
    out.extend_from_slice(data);
}

/// An optimiser's state as bytes.
pub(crate) fn optimizer_bytes(o: &burn::optim::ModuleOptimizer) -> Result<Vec<u8>, WeightsError> {
    o.clone().into_bytes().map(|b| b.to_vec()).map_err(|e| WeightsError::Record(format!("{e:?}")))
}

/// A fresh optimiser given saved state.
pub(crate) fn optimizer_from(
    fresh: burn::optim::ModuleOptimizer,
    data: &[u8],
) -> Result<burn::optim::ModuleOptimizer, WeightsError> {
    fresh.from_bytes(Bytes::from_bytes_vec(data.to_vec())).map_err(|e| WeightsError::Record(format!("{e:?}")))
}

/// Splits the sections after a checkpoint's header.
pub(crate) fn read_sections(mut rest: &[u8]) -> Result<BTreeMap<String, &[u8]>, WeightsError> {
    let mut sections = BTreeMap::new();
    while !rest.is_empty() {
        if rest.len() < 2 {
            return Err(WeightsError::Truncated("section name length"));
        }
        let n = u16::from_le_bytes([rest[0], rest[1]]) as usize;
        let name = rest.get(2..2 + n).ok_or(WeightsError::Truncated("section name"))?;
        let len_at = 2 + n;
        let len = le_u64(rest, len_at, "section length")?;
        let len = usize::try_from(len).map_err(|_| WeightsError::Truncated("section data"))?;
        let end = (len_at + 8).checked_add(len).ok_or(WeightsError::Truncated("section data"))?;
        let data = rest.get(len_at + 8..end).ok_or(WeightsError::Truncated("section data"))?;
        sections.insert(String::from_utf8_lossy(name).into_owned(), data);
        rest = &rest[end..];
    }
    Ok(sections)
}

/// The `counters` section: `name=value` lines.
pub(crate) fn counters_text(counters: &Counters) -> String {
    counters.iter().map(|(k, v)| format!("{k}={v}\n")).collect()
}

pub(crate) fn parse_counters(data: &[u8]) -> Result<Counters, WeightsError> {
    let mut counters = Counters::new();
    for line in String::from_utf8_lossy(data).lines() {
        if let Some((k, v)) = line.split_once('=') {
            counters.insert(
                k.to_string(),
                v.parse().map_err(|_| WeightsError::Config(format!("counter {line:?}")))?,
            );
        }
    }
    Ok(counters)
}

pub fn encode_checkpoint(sac: &Sac, counters: &Counters) -> Result<Vec<u8>, WeightsError> {
    let mut out = header(CHECKPOINT_MAGIC, config_hash(&sac.config, &sac.shape));
    let mut section = |name: &str, data: &[u8]| push_section(&mut out, name, data);
    let opt = optimizer_bytes;
    section(
        "config",
        toml::to_string(&sac.config).map_err(|e| WeightsError::Config(e.to_string()))?.as_bytes(),
    );
    section("shape", format!("{} {} {}", sac.shape.beams, sac.shape.target, sac.shape.actions).as_bytes());
    section("actor", &record_bytes(&sac.actor)?);
    section("critics", &record_bytes(&sac.critics)?);
    section("targets", &record_bytes(&sac.targets)?);
    section("temperature", &record_bytes(&sac.temperature)?);
    section("actor_opt", &opt(&sac.actor_opt)?);
    section("critic_opt", &opt(&sac.critic_opt)?);
    section("alpha_opt", &opt(&sac.alpha_opt)?);
    let mut all = counters.clone();
    all.insert("updates".into(), sac.updates);
    section("counters", counters_text(&all).as_bytes());
    Ok(seal(out))
}

/// Decodes a checkpoint made for `config` and `shape` (the config hash must match; the
/// rest of `[policy]`, the learning rate say, may have changed and is taken from `config`).
pub fn decode_checkpoint(
    bytes: &[u8],
    config: &PolicyConfig,
    shape: &ObservationShape,
    device: &Device,
) -> Result<(Sac, Counters), WeightsError> {
    let rest = check_header(bytes, CHECKPOINT_MAGIC, "checkpoint", config_hash(config, shape))?;
    let sections = read_sections(rest)?;
    let get = |name: &str| sections.get(name).copied().ok_or_else(|| WeightsError::Missing(name.into()));
    let mut sac = Sac::on_device(config.clone(), *shape, device.clone());
    sac.actor = load(sac.actor, get("actor")?)?;
    sac.critics = load::<Critics>(sac.critics, get("critics")?)?;
    sac.targets = load::<Critics>(sac.targets, get("targets")?)?.no_grad();
    sac.temperature = load::<Temperature>(sac.temperature, get("temperature")?)?;
    // Each optimiser is built as `Sac` builds it (with this config's clipping), then given
    // its saved state.
    let opt = |fresh: burn::optim::ModuleOptimizer, name: &str| optimizer_from(fresh, get(name)?);
    sac.actor_opt = opt(crate::sac::adam(config), "actor_opt")?;
    sac.critic_opt = opt(crate::sac::adam(config), "critic_opt")?;
    sac.alpha_opt = opt(AdamConfig::new().init(), "alpha_opt")?;
    let mut counters = parse_counters(get("counters")?)?;
    sac.updates = counters.remove("updates").unwrap_or(0);
    match sac.non_finite_parameters() {
        0 => Ok((sac, counters)),
        count => Err(WeightsError::NonFinite { what: "checkpoint's networks", count }),
    }
}

/// Reads a checkpoint from `path`.
pub fn load_checkpoint(
    path: &Path,
    config: &PolicyConfig,
    shape: &ObservationShape,
    device: &Device,
) -> Result<(Sac, Counters), WeightsError> {
    let bytes = std::fs::read(path)
        .map_err(|source| WeightsError::Io { path: path.display().to_string(), source })?;
    decode_checkpoint(&bytes, config, shape, device)
        .map_err(|e| WeightsError::InFile { path: path.display().to_string(), source: Box::new(e) })
}

/// [`average_actors`] of weights files (`escape average`): each read and named by its path.
pub fn average_files(
    paths: &[std::path::PathBuf],
    config: &PolicyConfig,
    shape: &ObservationShape,
) -> Result<Vec<u8>, WeightsError> {
    let mut files = Vec::new();
    for p in paths {
        let bytes =
            std::fs::read(p).map_err(|source| WeightsError::Io { path: p.display().to_string(), source })?;
        files.push((p.display().to_string(), bytes));
    }
    let named: Vec<(&str, &[u8])> = files.iter().map(|(n, b)| (n.as_str(), b.as_slice())).collect();
    average_actors(&named, config, shape)
}

impl Sac {
    /// Fresh networks from `seed` as [`Sac::seeded`] makes them on the CPU, then moved to
    /// `device` (an autodiff device from [`crate::device::open_autodiff`]): the same seed
    /// gives the same initial weights whatever the device.
    pub fn seeded_on(
        config: PolicyConfig,
        shape: ObservationShape,
        seed: u64,
        device: &Device,
    ) -> Result<Self, WeightsError> {
        let sac = Self::seeded(config, shape, seed);
        if *device == sac.device { Ok(sac) } else { sac.to_device(device) }
    }

    /// This learner's whole state (networks, optimisers, temperature, update count) on
    /// another device, through the checkpoint's bytes (so it lives beside the format).
    pub fn to_device(&self, device: &Device) -> Result<Self, WeightsError> {
        let bytes = encode_checkpoint(self, &Default::default())?;
        let (sac, _) = decode_checkpoint(&bytes, &self.config, &self.shape, device)?;
        Ok(sac)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corrupt_weights_and_format_1_without_a_checksum_are_refused() {
        let (config, shape) =
            (PolicyConfig::default(), ObservationShape { beams: 16, target: 5, actions: 42 });
        let device = Device::flex();
        let actor = PolicyNet::new(&config, &shape, &device);
        let bytes = encode_actor(&actor, &config, &shape, 7).unwrap();
        assert_eq!(decode_actor(&bytes, &config, &shape, &device).unwrap().1, 7);
        // One flipped byte anywhere: refused by its checksum, never loaded.
        for at in [20, bytes.len() / 2, bytes.len() - 5] {
            let mut bad = bytes.clone();
            bad[at] ^= 0x20;
            let e = decode_actor(&bad, &config, &shape, &device).err().unwrap();
            assert!(e.to_string().contains("corrupt weights") && e.to_string().contains("CRC32C"), "{e}");
        }
        // Round 1's format (no checksum) is refused, naming the command that upgrades it.
        let mut v1 = bytes[..bytes.len() - 4].to_vec();
        v1[4..8].copy_from_slice(&1u32.to_le_bytes());
        let e = decode_actor(&v1, &config, &shape, &device).err().unwrap();
        assert!(matches!(e, WeightsError::NoChecksum { .. }), "{e}");
        assert!(e.to_string().contains("weights-add-checksum.py"), "{e}");
    }

    /// Weights that are finite but unusable (every parameter x1e30: every answer NaN) are
    /// refused by the probe when they are loaded, not served.
    #[test]
    fn finite_but_unusable_weights_fail_the_probe() {
        use burn::module::{ModuleMapper, Param};
        use burn::tensor::Tensor;
        struct Scale;
        impl ModuleMapper for Scale {
            fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
                p.map(|t| t.mul_scalar(1.0e30))
            }
        }
        let (config, shape) =
            (PolicyConfig::default(), ObservationShape { beams: 16, target: 5, actions: 42 });
        let device = Device::flex();
        let actor = PolicyNet::new(&config, &shape, &device);
        let fine = encode_actor(&actor, &config, &shape, 1).unwrap();
        assert!(crate::inference::Policy::from_weights(&fine, config.clone(), shape).is_ok());
        let scaled = actor.map(&mut Scale);
        assert_eq!(crate::sac::non_finite(&scaled), 0, "the parameters themselves are finite");
        let bytes = encode_actor(&scaled, &config, &shape, 2).unwrap();
        let e = crate::inference::Policy::from_weights(&bytes, config, shape).err().unwrap();
        assert!(matches!(e, WeightsError::Unusable { .. }), "{e}");
        assert!(e.to_string().contains("probe observation"), "{e}");
    }

    /// Weights with a NaN in them (a diverged learner's, checksum and all) are refused.
    #[test]
    fn non_finite_weights_are_refused() {
        use burn::module::{ModuleMapper, Param};
        use burn::tensor::Tensor;
        struct Poison(bool);
        impl ModuleMapper for Poison {
            fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
                if std::mem::replace(&mut self.0, false) { p.map(|t| t.mul_scalar(f32::NAN)) } else { p }
            }
        }
        let (config, shape) =
            (PolicyConfig::default(), ObservationShape { beams: 16, target: 5, actions: 42 });
        let device = Device::flex();
        let actor = PolicyNet::new(&config, &shape, &device).map(&mut Poison(true));
        assert!(crate::sac::non_finite(&actor) > 0);
        let bytes = encode_actor(&actor, &config, &shape, 9).unwrap();
        let e = decode_actor(&bytes, &config, &shape, &device).err().unwrap();
        assert!(matches!(e, WeightsError::NonFinite { .. }), "{e}");
        assert!(e.to_string().contains("NaN or infinite"), "{e}");
    }

    /// `average_actors` is the parameter-by-parameter mean, with the highest version; a
    /// file that does not decode is named.
    #[test]
    fn the_average_of_weights_is_their_parameter_mean() {
        use burn::module::{ModuleVisitor, Param};
        use burn::tensor::Tensor;
        struct Flat(Vec<f32>);
        impl ModuleVisitor for Flat {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                self.0.extend(p.val().into_data().iter::<f32>());
            }
        }
        let flat = |a: &PolicyNet| {
            let mut f = Flat(Vec::new());
            a.visit(&mut f);
            f.0
        };
        let (config, shape) =
            (PolicyConfig::default(), ObservationShape { beams: 16, target: 5, actions: 42 });
        let device = Device::flex();
        let nets: Vec<PolicyNet> = (0..3).map(|_| PolicyNet::new(&config, &shape, &device)).collect();
        let files: Vec<Vec<u8>> = nets
            .iter()
            .zip([5u64, 9, 7])
            .map(|(n, v)| encode_actor(n, &config, &shape, v).unwrap())
            .collect();
        let named: Vec<(&str, &[u8])> = files.iter().map(|f| ("w", f.as_slice())).collect();
        let mean = average_actors(&named, &config, &shape).unwrap();
        let (mean, version) = decode_actor(&mean, &config, &shape, &device).unwrap();
        assert_eq!(version, 9, "the highest input version");
        let (m, p): (Vec<f32>, Vec<Vec<f32>>) = (flat(&mean), nets.iter().map(flat).collect());
        assert_eq!(m.len(), p[0].len());
        assert!(p[0] != p[1], "the networks differ: the mean says something");
        for i in 0..m.len() {
            let want = (p[0][i] + p[1][i] + p[2][i]) / 3.0;
            assert!(
                (m[i] - want).abs() <= 1e-5 * (1.0 + want.abs()),
                "parameter {i}: {} against {want}",
                m[i]
            );
        }
        // One file: itself.
        let one = average_actors(&named[..1], &config, &shape).unwrap();
        assert_eq!(flat(&decode_actor(&one, &config, &shape, &device).unwrap().0), p[0]);
        // Nothing, or a file that is not weights: errors naming it.
        assert!(average_actors(&[], &config, &shape).is_err());
        let e = average_actors(&[("good", &files[0]), ("bad.weights", b"ESCWnot weights")], &config, &shape)
            .unwrap_err();
        assert!(e.to_string().contains("bad.weights"), "{e}");
    }
}
