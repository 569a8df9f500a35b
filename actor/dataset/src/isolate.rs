//! Reading an HDF5 file in a freshly started child process, so that a crash inside libhdf5
//! becomes an error.
//!
//! The child is this same program, started again (`/proc/self/exe`) with the file's path in
//! [`READER_ENV`]: a constructor that runs before `main` (and before any thread starts) sees
//! it, reads the file, writes the encoded dataset to stdout and exits. Why re-exec and not
//! fork: a forked child of a process that runs rayon, Zenoh and metrics threads may only do
//! async-signal-safe work, and reading HDF5 allocates, takes locks and calls into C; a fresh
//! process holds no lock another thread left taken. Why not a helper binary: the library is
//! linked into three programs (learner, clusterer, actor) and their tests, none of which should
//! need to find a fourth on disk, and the constructor makes every one of them a reader without
//! a line in its `main`.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

use super::{Dataset, DatasetError};

/// Set in the reader's environment to the file it reads.
const READER_ENV: &str = "SELECTIVE_SAMPLING_HDF5_READER";

type Reply = Result<Dataset, String>;

fn encode(reply: &Reply) -> Vec<u8> {
    // An encoding failure is reported as a reply that cannot decode: the parent then names it.
    bincode::serde::encode_to_vec(reply, bincode::config::standard()).unwrap_or_default()
}

/// The reader's whole life, before `main`: only in a process started by [`load`].
// SAFETY (of running before main): it touches only the environment, the file, stdout and the
// process's limits, none of which needs std's runtime set up by `main`.
#[ctor::ctor(unsafe)]
fn reader_entry() {
    let Some(path) = std::env::var_os(READER_ENV) else { return };
    let path = std::path::PathBuf::from(path);
    // A bad cap only leaves the reader as unbounded as its parent: read on.
    let _ = cap_memory(budget(&path));
    let bytes = encode(&Dataset::load_in_process(&path).map_err(|e| e.to_string()));
    let code = match std::io::stdout().lock().write_all(&bytes) {
        Ok(()) => 0,
        Err(_) => 2,
    };
    // The reader must not go on to run the program it was started as.
    std::process::exit(code);
}

pub(super) fn load(path: &Path) -> Result<Dataset, DatasetError> {
    let reader_failed = |what: String| DatasetError::Reader(format!("{}: {what}", path.display()));
    let out = Command::new("/proc/self/exe")
        .env(READER_ENV, path)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .output()
        .map_err(|e| reader_failed(format!("cannot start a reader process: {e}")))?;
    #[cfg(unix)]
    if let Some(signal) = std::os::unix::process::ExitStatusExt::signal(&out.status) {
        return Err(reader_failed(format!(
            "the reader died reading this file (signal {signal}): the file is malformed, or asks for more memory \
             than a file of its size can need ({} MiB)",
            budget(path) >> 20
        )));
    }
    if !out.status.success() {
        return Err(reader_failed(format!("the reader exited with {}", out.status)));
    }
    let (reply, _): (Reply, usize) = bincode::serde::decode_from_slice(&out.stdout, bincode::config::standard())
        .map_err(|e| reader_failed(format!("the reader's reply does not decode: {e}")))?;
    reply.map_err(DatasetError::Reader)
}

/// What reading a file may add to the reader's memory: what `check_array` lets its arrays
/// take ([`super::COMPRESSION`] bytes per byte stored), twice, since the reply is encoded once
/// more, and some more for the episodes and libhdf5's caches. (A fixed 160 bytes per byte
/// stored, from when the check allowed 64, killed the reader of the project's own 2.6 MB
/// dataset of 64×64 pictures.) A hostile header asks for far more (fuzzing: a superblock that
/// made `H5Fopen` itself zero 1.9 GB of a 13 kB file), and a capped allocation fails where an
/// uncapped one would have the kernel kill the process.
fn budget(path: &Path) -> u64 {
    let file = if path.is_dir() { path.join("data/main_data.hdf5") } else { path.to_path_buf() };
    let len = std::fs::metadata(file).map(|m| m.len()).unwrap_or(0);
    (256 << 20) + len.saturating_mul(2 * super::COMPRESSION + 32)
}

/// Caps this process's address space at its present size plus `extra` bytes (RLIMIT_AS), so
/// that an allocation past it fails, in libhdf5's C code as in ours. For a process that only
/// reads a file: the reader, or a fuzzer.
pub fn cap_memory(extra: u64) -> std::io::Result<()> {
    // The first field of statm is the virtual size in pages.
    let statm = std::fs::read_to_string("/proc/self/statm")?;
    let pages: u64 = statm
        .split_whitespace()
        .next()
        .and_then(|p| p.parse().ok())
        .ok_or_else(|| std::io::Error::other(format!("/proc/self/statm reads {statm:?}")))?;
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) }.max(4096) as u64;
    let limit = pages.saturating_mul(page).saturating_add(extra);
    let mut rlim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: `rlim` is a valid rlimit to write for the duration of the call.
    if unsafe { libc::getrlimit(libc::RLIMIT_AS, &mut rlim) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    // Only the soft limit, and never past the hard one: raising that needs privileges, and a
    // second cap (a test after a fuzz target) must still succeed.
    rlim.rlim_cur = limit.min(rlim.rlim_max);
    // SAFETY: as above, to read.
    if unsafe { libc::setrlimit(libc::RLIMIT_AS, &rlim) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}
