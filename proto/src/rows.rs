//! Observation storage for ring buffers (the learner's replay, the clusterer's recent
//! transitions): f32 rows, or pictures as one byte per value, a quarter of the memory.

/// Observation rows: `f32`, or one byte per value for pictures (whole numbers 0–255).
#[derive(Clone, Debug)]
pub enum ObsRows {
    F32(Vec<f32>),
    U8(Vec<u8>),
}

impl ObsRows {
    /// Whether `v` can be held: any row as f32, a picture row only of whole numbers 0–255.
    pub fn fits(&self, v: &[f32]) -> bool {
        match self {
            ObsRows::F32(_) => true,
            ObsRows::U8(_) => v.iter().all(|&x| crate::nets::is_pixel(x)),
        }
    }

    /// Appends `v` (checked by [`ObsRows::fits`], so a byte cast is exact).
    pub fn push(&mut self, v: &[f32]) {
        match self {
            ObsRows::F32(d) => d.extend_from_slice(v),
            ObsRows::U8(d) => d.extend(v.iter().map(|&x| x as u8)),
        }
    }

    /// Overwrites the values from `start` with `v`.
    pub fn write(&mut self, start: usize, v: &[f32]) {
        match self {
            ObsRows::F32(d) => d[start..start + v.len()].copy_from_slice(v),
            ObsRows::U8(d) => d[start..start + v.len()].iter_mut().zip(v).for_each(|(b, &x)| *b = x as u8),
        }
    }

    /// Appends `len` values from `start` to `out`, as f32.
    pub fn extend_into(&self, start: usize, len: usize, out: &mut Vec<f32>) {
        match self {
            ObsRows::F32(d) => out.extend_from_slice(&d[start..start + len]),
            ObsRows::U8(d) => out.extend(d[start..start + len].iter().map(|&b| f32::from(b))),
        }
    }

    /// An empty store of the same kind.
    pub fn empty_like(&self) -> ObsRows {
        match self {
            ObsRows::F32(_) => ObsRows::F32(Vec::new()),
            ObsRows::U8(_) => ObsRows::U8(Vec::new()),
        }
    }
}
