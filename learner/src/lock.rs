//! One learner per run folder. A second process resuming the same folder would truncate the
//! CSVs under the first one and overwrite its checkpoint, silently losing a run. The lock is the
//! OS's advisory file lock, which the kernel drops when its holder exits, so a crashed run never
//! leaves a stale lock behind.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::Write;
use std::path::Path;

use anyhow::Context;

pub const LOCK_FILE: &str = ".learner.lock";

/// Held for as long as a run writes to its folder.
#[derive(Debug)]
pub struct RunLock {
    _file: File,
}

impl RunLock {
    pub fn acquire(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join(LOCK_FILE);
        let mut file = OpenOptions::new()
            .create(true)
            .read(true)
            .write(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let holder = std::fs::read_to_string(&path).unwrap_or_default();
                let holder = holder.trim();
                let who = if holder.is_empty() { String::new() } else { format!(" (pid {holder})") };
                anyhow::bail!("{} is in use by another learner{who}; stop that one first or choose another --out", dir.display());
            }
            Err(TryLockError::Error(e)) => return Err(e).with_context(|| format!("cannot lock {}", path.display())),
        }
        // The pid is only for the message above; the lock itself is what counts.
        file.set_len(0).and_then(|()| write!(file, "{}", std::process::id())).ok();
        Ok(Self { _file: file })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_until_the_first_lets_go() {
        let dir = std::env::temp_dir().join(format!("ss-lock-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let first = RunLock::acquire(&dir).unwrap();
        let err = RunLock::acquire(&dir).unwrap_err().to_string();
        assert!(err.contains("in use by another learner") && err.contains(&format!("pid {}", std::process::id())), "{err}");
        drop(first);
        RunLock::acquire(&dir).expect("free again once the holder is gone");
        std::fs::remove_dir_all(&dir).ok();
    }
}
