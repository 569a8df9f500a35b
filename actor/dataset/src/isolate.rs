//! Reading an HDF5 file in a forked child, so that a crash inside libhdf5 becomes an error.
//!
//! Why fork and not a helper binary: the library is linked into three different programs
//! (learner, clusterer, actor) and tests, none of which should need to find a fourth on disk.
//! The child is forked while holding hdf5's global lock, so no other thread of the parent can
//! be halfway through an HDF5 call that the child would then wait on forever; the child only
//! reads, encodes, writes to a pipe and `_exit`s (no destructors, no logging).

use std::io::Read;
use std::os::fd::FromRawFd;
use std::path::Path;

use super::{Dataset, DatasetError};

type Reply = Result<Dataset, String>;

fn encode(reply: &Reply) -> Vec<u8> {
    // An encoding failure is reported as a reply that cannot decode: the parent then names it.
    bincode::serde::encode_to_vec(reply, bincode::config::standard()).unwrap_or_default()
}

pub(super) fn load(path: &Path) -> Result<Dataset, DatasetError> {
    let reader_failed = |what: String| DatasetError::Reader(format!("{}: {what}", path.display()));
    let mut fds = [0 as libc::c_int; 2];
    // SAFETY: `fds` has room for the two descriptors pipe(2) writes.
    if unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) } != 0 {
        return Err(reader_failed(format!("cannot create a pipe: {}", std::io::Error::last_os_error())));
    }
    let (read_fd, write_fd) = (fds[0], fds[1]);
    // SAFETY: the child runs only the reader and `_exit`; see the module comment for the lock.
    let pid = hdf5::sync::sync(|| unsafe { libc::fork() });
    if pid == 0 {
        // A bad cap only leaves the child as unbounded as the parent: read on.
        let _ = cap_memory(budget(path));
        let bytes = encode(&Dataset::load_in_process(path).map_err(|e| e.to_string()));
        let mut written = 0;
        while written < bytes.len() {
            // SAFETY: writes from a live buffer to the pipe's write end.
            let n = unsafe { libc::write(write_fd, bytes[written..].as_ptr().cast(), bytes.len() - written) };
            if n <= 0 {
                // SAFETY: ends the child without running the parent's destructors.
                unsafe { libc::_exit(2) };
            }
            written += n as usize;
        }
        // SAFETY: as above.
        unsafe { libc::_exit(0) };
    }
    // SAFETY: the parent owns both ends from here; closing ours lets the read see EOF.
    unsafe { libc::close(write_fd) };
    if pid < 0 {
        // SAFETY: the read end is ours and not yet wrapped.
        unsafe { libc::close(read_fd) };
        return Err(reader_failed(format!("cannot fork a reader: {}", std::io::Error::last_os_error())));
    }
    // SAFETY: `read_fd` is open and owned by nothing else.
    let mut pipe = unsafe { std::fs::File::from_raw_fd(read_fd) };
    let mut bytes = Vec::new();
    let read = pipe.read_to_end(&mut bytes);
    let mut status = 0;
    // SAFETY: waits for our own child.
    while unsafe { libc::waitpid(pid, &mut status, 0) } < 0 {
        if std::io::Error::last_os_error().kind() != std::io::ErrorKind::Interrupted {
            return Err(reader_failed(format!("cannot wait for the reader: {}", std::io::Error::last_os_error())));
        }
    }
    if libc::WIFSIGNALED(status) {
        let signal = libc::WTERMSIG(status);
        return Err(reader_failed(format!(
            "the reader died reading this file (signal {signal}): the file is malformed, or asks for more memory \
             than a file of its size can need ({} MiB)",
            budget(path) >> 20
        )));
    }
    if !libc::WIFEXITED(status) || libc::WEXITSTATUS(status) != 0 {
        return Err(reader_failed(format!("the reader exited with status {status}")));
    }
    read.map_err(|e| reader_failed(format!("cannot read the reader's reply: {e}")))?;
    let (reply, _): (Reply, usize) = bincode::serde::decode_from_slice(&bytes, bincode::config::standard())
        .map_err(|e| reader_failed(format!("the reader's reply does not decode: {e}")))?;
    reply.map_err(DatasetError::Reader)
}

/// What reading a file may add to the reader's memory: what `check_array` lets its arrays
/// take (up to 64 bytes read per byte stored, for compression), twice, since the reply is
/// encoded once more for the pipe, and some more for the episodes and libhdf5's caches. A
/// hostile header asks for far more (fuzzing: a superblock that made `H5Fopen` itself zero
/// 1.9 GB of a 13 kB file), and a capped allocation fails where an uncapped one would have the
/// kernel kill the process.
fn budget(path: &Path) -> u64 {
    let file = if path.is_dir() { path.join("data/main_data.hdf5") } else { path.to_path_buf() };
    let len = std::fs::metadata(file).map(|m| m.len()).unwrap_or(0);
    (256 << 20) + len.saturating_mul(160)
}

/// Caps this process's address space at its present size plus `extra` bytes (RLIMIT_AS), so
/// that an allocation past it fails, in libhdf5's C code as in ours. For a process that only
/// reads a file: the forked reader, or a fuzzer.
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
