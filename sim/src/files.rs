//! The one way the project writes a file: into a temporary file beside it, fsynced, then
//! renamed over it. A reader never sees half a file, and once the call returns the file is
//! on disk (a crash or a power cut leaves the old file or the new one, never a torn one).
//! Scenario files, weights, checkpoints (policy, PPO, replay), evaluation JSON, manifests,
//! the marks a restart reads back, certificates and keys all go through [`write_atomic_with`].

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

/// Writes `bytes` to `path` atomically and durably (see the module).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_atomic_with(path, false, |w| w.write_all(bytes))
}

/// As [`write_atomic`], readable by the owner only from its first byte (on Unix the
/// temporary file is created with mode 0600): for keys and tokens (`escape certs`).
pub fn write_secret(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_atomic_with(path, true, |w| w.write_all(bytes))
}

/// Streams a file through `write` into a temporary file in `path`'s folder (created if
/// missing), flushes and fsyncs it, then renames it to `path`; `secret` makes it mode 0600
/// on Unix. On an error the temporary file is removed and `path` is left as it was.
pub fn write_atomic_with<T>(
    path: &Path,
    secret: bool,
    write: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<T>,
) -> std::io::Result<T> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create(true).truncate(true);
    #[cfg(unix)]
    if secret {
        use std::os::unix::fs::OpenOptionsExt;
        // A leftover temporary file would keep its old mode: start from none.
        let _ = std::fs::remove_file(&tmp);
        o.mode(0o600);
    }
    #[cfg(not(unix))]
    let _ = secret;
    let result = (|| {
        let mut w = BufWriter::with_capacity(1 << 20, o.open(&tmp)?);
        let value = write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        drop(file);
        std::fs::rename(&tmp, path)?;
        Ok(value)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub").join("a.bin");
        write_atomic(&path, b"old").unwrap();
        let e = write_atomic_with(&path, false, |w| {
            w.write_all(b"half")?;
            Err::<(), _>(std::io::Error::other("disk full"))
        })
        .unwrap_err();
        assert_eq!(e.to_string(), "disk full");
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        let names: Vec<_> =
            std::fs::read_dir(path.parent().unwrap()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, vec![std::ffi::OsString::from("a.bin")], "no temporary file is left");
        assert_eq!(write_atomic_with(&path, false, |w| w.write_all(b"new").map(|_| 7)).unwrap(), 7);
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
    }

    #[cfg(unix)]
    #[test]
    fn a_secret_is_the_owners_only() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("key.pem");
        write_secret(&path, b"k").unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o777, 0o600);
    }
}
