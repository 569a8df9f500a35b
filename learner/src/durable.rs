//! Files that a crash or a power cut must leave either whole and old or whole and new: a
//! run's settings, its id, the checkpoint's parts and a rewritten CSV.

use std::io::Write;
use std::path::Path;

use anyhow::Context;

/// Flushes a file, or a directory's entries (the renames in it), to disk.
pub fn sync(path: &Path) -> anyhow::Result<()> {
    std::fs::File::open(path).and_then(|f| f.sync_all()).with_context(|| format!("cannot sync {}", path.display()))
}

/// Replaces `path` with `bytes`: written beside it, synced, and renamed over it, so that no
/// moment leaves a truncated file where the previous one was.
pub fn write(path: &Path, bytes: impl AsRef<[u8]>) -> anyhow::Result<()> {
    let name = path.file_name().with_context(|| format!("{} is not a file path", path.display()))?;
    let tmp = path.with_file_name(format!(".{}.tmp", name.to_string_lossy()));
    let written = std::fs::File::create(&tmp)
        .and_then(|mut file| file.write_all(bytes.as_ref()).and_then(|()| file.sync_all()))
        .with_context(|| format!("cannot write {}", tmp.display()))
        .and_then(|()| std::fs::rename(&tmp, path).with_context(|| format!("cannot replace {}", path.display())));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written?;
    match path.parent().filter(|p| !p.as_os_str().is_empty()) {
        Some(dir) => sync(dir),
        None => sync(Path::new(".")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_replaced_file_holds_the_new_bytes_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("ss-durable-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("config.toml");
        std::fs::write(&path, "old").unwrap();
        write(&path, "new = 1\n").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "new = 1\n");
        let names: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, ["config.toml"], "the temporary file is renamed, not left behind");
        // A folder where the file should go is an error that names it, and nothing is replaced.
        let err = write(&dir, "x").unwrap_err();
        assert!(format!("{err:#}").contains(&*dir.to_string_lossy()), "{err:#}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "new = 1\n");
        let stray = dir.with_file_name(format!(".{}.tmp", dir.file_name().unwrap().to_string_lossy()));
        assert!(!stray.exists(), "a failed replace removes its temporary");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
