//! TensorBoard event files (TFRecord framing around `tensorflow.Event` protobufs), scalars only.
//!
//! Hand-written: the format needs two protobuf messages and a CRC, about 60 lines, where the
//! available crates pull in a protobuf toolchain and image codecs.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::Context;

pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn key(field: u64, wire: u64, out: &mut Vec<u8>) {
    varint((field << 3) | wire, out);
}

fn bytes_field(field: u64, data: &[u8], out: &mut Vec<u8>) {
    key(field, 2, out);
    varint(data.len() as u64, out);
    out.extend_from_slice(data);
}

fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c::crc32c(data);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// `Event { wall_time = 1; step = 2; file_version = 3 | summary = 5 }`.
fn event(step: i64, body: (u64, &[u8])) -> Vec<u8> {
    let mut e = Vec::with_capacity(64 + body.1.len());
    key(1, 1, &mut e);
    e.extend_from_slice(&now().to_le_bytes());
    key(2, 0, &mut e);
    varint(step as u64, &mut e);
    bytes_field(body.0, body.1, &mut e);
    e
}

impl EventWriter {
    /// Creates a new events file in `dir` (TensorBoard reads every file there, so a resumed run
    /// adds a file rather than rewriting one).
    pub fn create(dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let host = std::env::var("HOSTNAME").unwrap_or_else(|_| "localhost".into());
        let name = format!("events.out.tfevents.{}.{host}.{}", now() as u64, std::process::id());
        let path = dir.join(name);
        let file = File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
        let mut w = Self { path, out: BufWriter::new(file) };
        w.record(&event(0, (3, b"brain.Event:2")))?;
        Ok(w)
    }

    fn record(&mut self, data: &[u8]) -> anyhow::Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        self.out.write_all(&len)?;
        self.out.write_all(&masked_crc(&len).to_le_bytes())?;
        self.out.write_all(data)?;
        self.out.write_all(&masked_crc(data).to_le_bytes())?;
        Ok(())
    }

    /// Writes scalars `(tag, value)` at `step`: `Summary { repeated Value value = 1 }`,
    /// `Value { tag = 1; simple_value = 2 }`.
    pub fn scalars(&mut self, step: u64, values: &[(&str, f64)]) -> anyhow::Result<()> {
        let mut summary = Vec::new();
        for (tag, v) in values {
            let mut value = Vec::new();
            bytes_field(1, tag.as_bytes(), &mut value);
            key(2, 5, &mut value);
            value.extend_from_slice(&(*v as f32).to_le_bytes());
            bytes_field(1, &value, &mut summary);
        }
        self.record(&event(step as i64, (5, &summary))).with_context(|| format!("cannot write {}", self.path.display()))
    }

    pub fn flush(&mut self) -> anyhow::Result<()> {
        Ok(self.out.flush()?)
    }

    pub fn sync(&mut self) -> anyhow::Result<()> {
        self.out.flush()?;
        Ok(self.out.get_ref().sync_data()?)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn crc32c_matches_the_standard_check_value() {
        // CRC-32C("123456789") = 0xE3069283 (RFC 3720).
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
        let mut v = Vec::new();
        super::varint(300, &mut v);
        assert_eq!(v, [0xAC, 0x02]);
    }
}
