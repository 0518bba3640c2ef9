//! Where the networks run: burn's CPU `flex` backend (the default, always built) or a GPU
//! backend compiled in by a cargo feature (`cuda`, `wgpu`, `vulkan`), chosen by name
//! (`learner.device` in the config, `escape bench learner --device`).
//!
//! The device changes where the arithmetic happens and nothing else: weights and checkpoints
//! are read back to the host as little-endian f32 whatever the device, so a learner on a GPU
//! writes the same files a CPU one does, and a CPU actor or `escape serve` reads them
//! (`policy/tests/backend.rs` compares an update on the two).

use burn::tensor::Device;

/// The names [`open`] takes, each with the cargo feature it needs.
pub const NAMES: [(&str, &str); 4] =
    [("cpu", "(always built)"), ("cuda", "cuda"), ("wgpu", "wgpu"), ("vulkan", "vulkan")];

/// Why a device could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error("unknown device {0:?}: expected one of cpu, cuda, wgpu, vulkan")]
    Unknown(String),
    #[error(
        "device {name:?} needs the cargo feature `{feature}`, which this binary was built without \
         (build with `cargo build --release --features {feature}`; built in: {built})"
    )]
    NotBuilt { name: String, feature: &'static str, built: String },
    #[error("device {name:?} is built in but did not start: {reason}")]
    Unavailable { name: String, reason: String },
}

/// The device names this binary can open (`cpu` always).
pub fn built() -> Vec<&'static str> {
    let mut names = vec!["cpu"];
    if cfg!(feature = "cuda") {
        names.push("cuda");
    }
    if cfg!(feature = "wgpu") {
        names.push("wgpu");
    }
    if cfg!(feature = "vulkan") {
        names.push("vulkan");
    }
    names
}

/// The device `name` names, without autodiff (inference), checked to run: a GPU backend is
/// started and made to compute one small sum before it is returned, so a machine without
/// the GPU or its driver gives an error here, not a panic in the middle of a training run.
pub fn open(name: &str) -> Result<Device, DeviceError> {
    let name = name.trim().to_ascii_lowercase();
    let device = match name.as_str() {
        "cpu" | "flex" => return Ok(Device::flex()),
        "cuda" => cuda()?,
        "wgpu" => wgpu()?,
        "vulkan" => vulkan()?,
        _ => return Err(DeviceError::Unknown(name)),
    };
    probe(&name, device)
}

/// [`open`] with autodiff, for a learner.
pub fn open_autodiff(name: &str) -> Result<Device, DeviceError> {
    open(name).map(|d| d.autodiff())
}

/// Whether `device` is the CPU's flex backend (with autodiff or without).
pub fn is_cpu(device: &Device) -> bool {
    *device == Device::flex() || *device == Device::flex().autodiff()
}

/// A short description of `device` for logs and benches.
pub fn describe(device: &Device) -> String {
    if is_cpu(device) { "burn flex backend (CPU)".into() } else { format!("{device:?}") }
}

fn not_built(name: &str, feature: &'static str) -> DeviceError {
    DeviceError::NotBuilt { name: name.into(), feature, built: built().join(", ") }
}

#[cfg(feature = "cuda")]
fn cuda() -> Result<Device, DeviceError> {
    Ok(Device::cuda(0))
}
#[cfg(not(feature = "cuda"))]
fn cuda() -> Result<Device, DeviceError> {
    Err(not_built("cuda", "cuda"))
}

#[cfg(feature = "wgpu")]
fn wgpu() -> Result<Device, DeviceError> {
    Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice))
}
#[cfg(not(feature = "wgpu"))]
fn wgpu() -> Result<Device, DeviceError> {
    Err(not_built("wgpu", "wgpu"))
}

#[cfg(feature = "vulkan")]
fn vulkan() -> Result<Device, DeviceError> {
    Ok(Device::vulkan(burn::tensor::DeviceKind::DefaultDevice))
}
#[cfg(not(feature = "vulkan"))]
fn vulkan() -> Result<Device, DeviceError> {
    Err(not_built("vulkan", "vulkan"))
}

thread_local! {
    static PROBING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether this thread is probing a GPU device now, where a panic is expected and caught:
/// a process-wide panic hook that stops the process on any panic lets this one through.
pub fn probing() -> bool {
    PROBING.with(|p| p.get())
}

/// Runs one small computation on `device`. The GPU runtimes start lazily and panic when
/// there is no adapter or driver; that panic is caught here and turned into an error (the
/// one place the crate catches one: a missing GPU is the caller's input, not a bug). The
/// backend's own panic message is printed to stderr as it happens, then returned here.
#[allow(dead_code)] // Only the GPU features call it.
fn probe(name: &str, device: Device) -> Result<Device, DeviceError> {
    use burn::tensor::{Tensor, TensorData};
    let dev = device.clone();
    PROBING.with(|p| p.set(true));
    let outcome = std::panic::catch_unwind(move || {
        let t: Tensor<1> = Tensor::from_data(TensorData::new(vec![1.0f32, 2.0, 3.0], [3]), &dev);
        t.sum().into_scalar::<f32>()
    });
    PROBING.with(|p| p.set(false));
    match outcome {
        Ok(s) if (s - 6.0).abs() < 1e-6 => Ok(device),
        Ok(s) => Err(DeviceError::Unavailable { name: name.into(), reason: format!("1 + 2 + 3 gave {s}") }),
        Err(panic) => {
            let reason = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "the backend panicked while starting".into());
            Err(DeviceError::Unavailable { name: name.into(), reason })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_always_opens_and_a_wrong_name_is_named() {
        assert!(open("cpu").is_ok_and(|d| is_cpu(&d)));
        assert!(open(" CPU ").is_ok_and(|d| is_cpu(&d)));
        assert!(open_autodiff("flex").is_ok_and(|d| is_cpu(&d)));
        let e = open("tpu").unwrap_err().to_string();
        assert!(e.contains("\"tpu\"") && e.contains("cpu, cuda, wgpu, vulkan"), "{e}");
    }

    #[test]
    fn a_backend_not_built_in_says_which_feature_it_needs() {
        for (name, feature) in NAMES.iter().skip(1) {
            if built().contains(name) {
                continue;
            }
            let e = open(name).unwrap_err().to_string();
            assert!(e.contains(&format!("`{feature}`")) && e.contains("built in: cpu"), "{e}");
        }
    }
}
