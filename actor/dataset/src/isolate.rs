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
            "the HDF5 library crashed reading this file (signal {signal}); the file is malformed"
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
