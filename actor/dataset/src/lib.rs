//! Expert demonstrations on disk: Minari's HDF5 layout (written and read) and D4RL's (read).
//!
//! Minari (0.5): `DIR/data/main_data.hdf5` with one group `episode_{i}` per episode holding
//! `observations` (T+1 rows: the last is the final observation), `actions`, `rewards`,
//! `terminations`, `truncations`, and attributes `id`, `total_steps`, `seed`; plus
//! `DIR/data/metadata.json` (dataset id, spaces, totals). D4RL: one file with flat
//! `observations`, `actions`, `rewards`, `terminals`, `timeouts` (and `next_observations`).
//!
//! ```
//! use std::path::Path;
//!
//! let data = dataset::Dataset::load(Path::new("../../datasets/hopper-v3-expert"))?;
//! assert_eq!((data.obs_dim, data.act_dim), (11, 3));
//! assert!(!data.transitions().is_empty());
//! // A file that is not a dataset is an error that names it.
//! let err = dataset::Dataset::load(Path::new("Cargo.toml")).unwrap_err();
//! assert!(err.to_string().contains("Cargo.toml"), "{err}");
//! # Ok::<(), dataset::DatasetError>(())
//! ```

use std::path::{Path, PathBuf};

use proto::BoxSpace;

mod isolate;

pub use isolate::cap_memory;

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{file}: {what}")]
    Format { file: PathBuf, what: String },
    #[error("{file}: field '{field}': {what}")]
    Field { file: PathBuf, field: String, what: String },
    #[error("{file}: {source}")]
    Hdf5 { file: PathBuf, source: hdf5::Error },
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    /// The child that read the file failed; its message names the file.
    #[error("{0}")]
    Reader(String),
}

/// One episode: `observations` has one row more than `actions` (the final observation).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Episode {
    pub observations: Vec<f64>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f64>,
    pub terminations: Vec<bool>,
    pub truncations: Vec<bool>,
    pub seed: Option<u64>,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    pub fn episode_return(&self) -> f64 {
        self.rewards.iter().sum()
    }
}

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Dataset {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub episodes: Vec<Episode>,
    /// The environment it was recorded on, when the file says.
    pub env_id: Option<String>,
}

impl Dataset {
    pub fn total_steps(&self) -> usize {
        self.episodes.iter().map(Episode::len).sum()
    }

    pub fn returns(&self) -> Vec<f64> {
        self.episodes.iter().map(Episode::episode_return).collect()
    }

    /// Every step as a transition, in episode order.
    pub fn transitions(&self) -> Vec<proto::Transition> {
        let (o, a) = (self.obs_dim, self.act_dim);
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        let mut out = Vec::with_capacity(self.total_steps());
        for e in &self.episodes {
            for t in 0..e.len() {
                out.push(proto::Transition {
                    obs: f32s(&e.observations[t * o..(t + 1) * o]),
                    action: e.actions[t * a..(t + 1) * a].to_vec(),
                    reward: e.rewards[t] as f32,
                    next_obs: f32s(&e.observations[(t + 1) * o..(t + 2) * o]),
                    terminated: e.terminations[t],
                    truncated: e.truncations[t],
                });
            }
        }
        out
    }

    /// Loads a Minari dataset folder (or its `main_data.hdf5`) or a D4RL-style HDF5 file.
    ///
    /// The file is read in a child process (this program, started again): libhdf5 itself can
    /// crash on a malformed file (fuzzing found a segfault in `H5Dopen2` of Debian's 1.10.8),
    /// and a bad dataset must be an error naming the file, not the end of a run that has a
    /// replay and checkpoints to lose.
    pub fn load(path: &Path) -> Result<Self, DatasetError> {
        isolate::load(path)
    }

    /// [`Dataset::load`] in this process: faster, but a file that crashes libhdf5 crashes the
    /// caller too (what a fuzzer wants to see).
    pub fn load_in_process(path: &Path) -> Result<Self, DatasetError> {
        let file = if path.is_dir() { path.join("data/main_data.hdf5") } else { path.to_path_buf() };
        if !file.is_file() {
            return Err(DatasetError::Format { file, what: "no such file (expected a Minari folder or an HDF5 file)".into() });
        }
        let h5 = hdf5::File::open(&file).map_err(|source| DatasetError::Hdf5 { file: file.clone(), source })?;
        let names = h5.member_names().map_err(|source| DatasetError::Hdf5 { file: file.clone(), source })?;
        let ds = if names.iter().any(|n| n.starts_with("episode_")) {
            read_minari(&h5, &file, &names)?
        } else if names.iter().any(|n| n == "observations") {
            read_d4rl(&h5, &file)?
        } else {
            return Err(DatasetError::Format { file, what: "neither Minari episode groups nor D4RL arrays".into() });
        };
        ds.check_finite(&file)?;
        Ok(ds)
    }

    /// Refuses a dataset whose dimensions do not match the environment it is used with.
    pub fn check_dims(&self, file: &Path, obs_dim: usize, act_dim: usize) -> Result<(), DatasetError> {
        for (field, got, want) in [("observations", self.obs_dim, obs_dim), ("actions", self.act_dim, act_dim)] {
            if got != want {
                return Err(DatasetError::Field {
                    file: file.to_path_buf(),
                    field: field.into(),
                    what: format!("has {got} columns, the environment needs {want}"),
                });
            }
        }
        Ok(())
    }

    fn check_finite(&self, file: &Path) -> Result<(), DatasetError> {
        for (i, e) in self.episodes.iter().enumerate() {
            let bad = |field: &str| DatasetError::Field {
                file: file.to_path_buf(),
                field: format!("episode_{i}/{field}"),
                what: "holds NaN or infinite values".into(),
            };
            if e.observations.iter().any(|v| !v.is_finite()) {
                return Err(bad("observations"));
            }
            if e.actions.iter().any(|v| !v.is_finite()) {
                return Err(bad("actions"));
            }
            if e.rewards.iter().any(|v| !v.is_finite()) {
                return Err(bad("rewards"));
            }
        }
        Ok(())
    }

    /// Writes the dataset as Minari's HDF5 layout under `dir` (which must not exist yet).
    pub fn write_minari(
        &self,
        dir: &Path,
        dataset_id: &str,
        observation_space: &BoxSpace,
        action_space: &BoxSpace,
        algorithm: &str,
    ) -> Result<(), DatasetError> {
        let data = dir.join("data");
        let file = data.join("main_data.hdf5");
        if dir.exists() {
            return Err(DatasetError::Format { file: dir.to_path_buf(), what: "already exists; not overwriting".into() });
        }
        // What the reader would refuse is not written: a NaN reward from a gym env, say.
        self.check_finite(&file)?;
        std::fs::create_dir_all(&data).map_err(|source| DatasetError::Io { file: data.clone(), source })?;
        let h5err = |source| DatasetError::Hdf5 { file: file.clone(), source };
        let h5 = hdf5::File::create(&file).map_err(h5err)?;
        for (i, e) in self.episodes.iter().enumerate() {
            let g = h5.create_group(&format!("episode_{i}")).map_err(h5err)?;
            g.new_attr::<i64>().create("id").and_then(|a| a.write_scalar(&(i as i64))).map_err(h5err)?;
            g.new_attr::<i64>().create("total_steps").and_then(|a| a.write_scalar(&(e.len() as i64))).map_err(h5err)?;
            if let Some(seed) = e.seed {
                g.new_attr::<i64>().create("seed").and_then(|a| a.write_scalar(&(seed as i64))).map_err(h5err)?;
            }
            let t = e.len();
            // Compressed (one chunk per episode) because ant's observations are mostly contact-force
            // columns that stay zero; readers (h5py, Minari) decompress transparently.
            g.new_dataset::<f64>()
                .shape((t + 1, self.obs_dim))
                .chunk((t + 1, self.obs_dim))
                .shuffle()
                .deflate(4)
                .create("observations")
                .and_then(|d| d.write_raw(e.observations.as_slice()))
                .map_err(h5err)?;
            g.new_dataset::<f32>()
                .shape((t, self.act_dim))
                .create("actions")
                .and_then(|d| d.write_raw(e.actions.as_slice()))
                .map_err(h5err)?;
            g.new_dataset::<f64>().shape(t).create("rewards").and_then(|d| d.write_raw(e.rewards.as_slice())).map_err(h5err)?;
            g.new_dataset::<bool>()
                .shape(t)
                .create("terminations")
                .and_then(|d| d.write_raw(e.terminations.as_slice()))
                .map_err(h5err)?;
            g.new_dataset::<bool>()
                .shape(t)
                .create("truncations")
                .and_then(|d| d.write_raw(e.truncations.as_slice()))
                .map_err(h5err)?;
        }
        drop(h5);
        let metadata = format!(
            concat!(
                "{{\"total_episodes\": {}, \"total_steps\": {}, \"data_format\": \"hdf5\", \"jpeg_encoding\": false, ",
                "\"observation_space\": {}, \"action_space\": {}, \"dataset_id\": {}, \"algorithm_name\": {}, ",
                "\"minari_version\": \"0.5.4\", \"env_id\": {}}}"
            ),
            self.episodes.len(),
            self.total_steps(),
            json_string(&space_json(observation_space, "float64")),
            json_string(&space_json(action_space, "float32")),
            json_string(dataset_id),
            json_string(algorithm),
            json_string(self.env_id.as_deref().unwrap_or("")),
        );
        let meta = data.join("metadata.json");
        std::fs::write(&meta, metadata).map_err(|source| DatasetError::Io { file: meta, source })
    }
}

fn json_string(s: &str) -> String {
    serde_json::to_string(s).unwrap_or_else(|_| "\"\"".into())
}

/// gymnasium's Box as Minari serialises it; Python's json writes ±inf as ±Infinity.
fn space_json(space: &BoxSpace, dtype: &str) -> String {
    let nums = |v: &[f64]| {
        let items: Vec<String> = v
            .iter()
            .map(|x| match x {
                x if *x == f64::INFINITY => "Infinity".to_string(),
                x if *x == f64::NEG_INFINITY => "-Infinity".to_string(),
                x => format!("{x:?}"),
            })
            .collect();
        format!("[{}]", items.join(", "))
    };
    format!(
        "{{\"type\": \"Box\", \"dtype\": \"{dtype}\", \"shape\": [{}], \"low\": {}, \"high\": {}}}",
        space.dim(),
        nums(space.low()),
        nums(space.high())
    )
}

/// Bytes an array may take in memory per byte it stores. Pictures compress far better than
/// states: the lane-change camera's episodes, written as f64 by `learner record`, shrink
/// 75-fold (a cap of 64 refused the project's own dataset). 1024 still holds a 1 MB file to at
/// most 1 GB of reading; the reader's memory cap ([`isolate`]) follows from it.
pub(crate) const COMPRESSION: u64 = 1024;

/// Checks an array before it is read: it must hold one of the standard numeric types, and may
/// not claim more values than its stored bytes can hold, with room for compression. Both found by
/// fuzzing: a few flipped header bytes asked for exabytes, and an odd datatype sent HDF5's
/// conversion search into a loop that grows with every such file it has seen. The stored bytes
/// are bounded by the file's length as well as by HDF5's storage size, which for a contiguous
/// array is only what the header declares (fuzzing again: a lying layout passed the first check
/// and the read asked for gigabytes). So arrays in external files are refused; Minari and D4RL
/// write none.
fn check_array(d: &hdf5::Dataset, file: &Path, err: impl Fn(String) -> DatasetError) -> Result<(), DatasetError> {
    // Every array is read as f64 or bool, and a flag array may be read as f64 after a failed
    // bool read: what it takes in memory is at most 8 bytes a value.
    const READ_SIZE: u64 = 8;
    let dtype = d.dtype().map_err(|e| err(format!("has no readable type ({e})")))?;
    let standard = [
        hdf5::Datatype::from_type::<f64>(),
        hdf5::Datatype::from_type::<f32>(),
        hdf5::Datatype::from_type::<i64>(),
        hdf5::Datatype::from_type::<i32>(),
        hdf5::Datatype::from_type::<i8>(),
        hdf5::Datatype::from_type::<u8>(),
        hdf5::Datatype::from_type::<bool>(),
    ];
    if !standard.iter().any(|t| t.as_ref().is_ok_and(|t| *t == dtype)) {
        // Not the type's description: a hostile enum's member names need not be UTF-8, and
        // hdf5's Debug of them panics.
        return Err(err(format!("has a {}-byte type that is not a little-endian float, integer or boolean", dtype.size())));
    }
    // Not `d.size()`: the product of a lying shape overflows.
    let shape = d.shape();
    // Every field is a column or a table. Debian's libhdf5 1.10 does not check that a chunked
    // array's chunks have its rank, and reading one whose do not (fuzzing: a scalar or a 1-D
    // array with 2-D chunks) loops, allocating until the process is killed.
    if !(1..=2).contains(&shape.len()) {
        return Err(err(format!("has shape {shape:?}, expected 1-D or 2-D")));
    }
    if let Some(chunk) = d.chunk()
        && chunk.len() != shape.len()
    {
        return Err(err(format!("is stored in {}-D chunks {chunk:?} but has shape {shape:?}", chunk.len())));
    }
    let values = shape.iter().try_fold(1u64, |n, &k| n.checked_mul(k as u64)).unwrap_or(u64::MAX);
    let claimed = values.saturating_mul(READ_SIZE.max(dtype.size() as u64));
    let file_len = std::fs::metadata(file).map(|m| m.len()).map_err(|e| err(format!("cannot measure the file ({e})")))?;
    let stored = d.storage_size().min(file_len);
    let allowed = stored.saturating_mul(COMPRESSION).saturating_add(64 << 10);
    if claimed > allowed {
        return Err(err(format!(
            "has shape {shape:?} ({claimed} bytes to read) but stores only {stored} bytes (HDF5 says {}, the file has {file_len})",
            d.storage_size()
        )));
    }
    // libhdf5 allocates a whole chunk to read one, whatever the shape says.
    let chunk_bytes =
        d.chunk().map(|c| c.iter().try_fold(dtype.size() as u64, |n, &k| n.checked_mul(k as u64)).unwrap_or(u64::MAX));
    if let Some(bytes) = chunk_bytes
        && bytes > allowed
    {
        return Err(err(format!("has chunks of {bytes} bytes but stores only {stored} bytes")));
    }
    Ok(())
}

fn read_f64(g: &hdf5::Group, file: &Path, field: &str, prefix: &str) -> Result<(Vec<f64>, Vec<usize>), DatasetError> {
    let err = |what: String| DatasetError::Field { file: file.to_path_buf(), field: format!("{prefix}{field}"), what };
    let d = g.dataset(field).map_err(|e| err(format!("missing or unreadable ({e})")))?;
    check_array(&d, file, err)?;
    let shape = d.shape();
    let v = d.read_raw::<f64>().map_err(|e| err(format!("cannot be read as numbers ({e})")))?;
    Ok((v, shape))
}

fn read_flags(g: &hdf5::Group, file: &Path, field: &str, prefix: &str) -> Result<Vec<bool>, DatasetError> {
    let err = |what: String| DatasetError::Field { file: file.to_path_buf(), field: format!("{prefix}{field}"), what };
    let d = g.dataset(field).map_err(|e| err(format!("missing or unreadable ({e})")))?;
    check_array(&d, file, err)?;
    if let Ok(v) = d.read_raw::<bool>() {
        return Ok(v);
    }
    // Some writers store flags as numbers.
    d.read_raw::<f64>().map(|v| v.into_iter().map(|x| x != 0.0).collect()).map_err(|e| err(format!("not booleans ({e})")))
}

fn columns(shape: &[usize], file: &Path, field: &str) -> Result<usize, DatasetError> {
    match shape {
        [_, d] => Ok(*d),
        [_] => Ok(1),
        _ => Err(DatasetError::Field {
            file: file.to_path_buf(),
            field: field.into(),
            what: format!("has shape {shape:?}, expected 2-D"),
        }),
    }
}

fn read_minari(h5: &hdf5::File, file: &Path, names: &[String]) -> Result<Dataset, DatasetError> {
    let mut ids: Vec<usize> = names.iter().filter_map(|n| n.strip_prefix("episode_")?.parse().ok()).collect();
    ids.sort_unstable();
    let mut episodes = Vec::with_capacity(ids.len());
    let (mut obs_dim, mut act_dim) = (None, None);
    for id in ids {
        let prefix = format!("episode_{id}/");
        let g = h5.group(&format!("episode_{id}")).map_err(|source| DatasetError::Hdf5 { file: file.to_path_buf(), source })?;
        let (obs, oshape) = read_f64(&g, file, "observations", &prefix)?;
        let (act, ashape) = read_f64(&g, file, "actions", &prefix)?;
        let (rewards, _) = read_f64(&g, file, "rewards", &prefix)?;
        let terminations = read_flags(&g, file, "terminations", &prefix)?;
        let truncations = read_flags(&g, file, "truncations", &prefix)?;
        let (od, ad) =
            (columns(&oshape, file, &format!("{prefix}observations"))?, columns(&ashape, file, &format!("{prefix}actions"))?);
        let t = rewards.len();
        let field_err =
            |field: &str, what: String| DatasetError::Field { file: file.to_path_buf(), field: format!("{prefix}{field}"), what };
        if oshape[0] != t + 1 {
            return Err(field_err("observations", format!("has {} rows for {t} steps (needs {})", oshape[0], t + 1)));
        }
        if ashape[0] != t || terminations.len() != t || truncations.len() != t {
            return Err(field_err(
                "actions",
                format!(
                    "{} actions / {} terminations / {} truncations for {t} rewards",
                    ashape[0],
                    terminations.len(),
                    truncations.len()
                ),
            ));
        }
        for (dim, seen, field) in [(od, &mut obs_dim, "observations"), (ad, &mut act_dim, "actions")] {
            match seen {
                Some(d) if *d != dim => return Err(field_err(field, format!("has {dim} columns, earlier episodes {d}"))),
                _ => *seen = Some(dim),
            }
        }
        let seed = g.attr("seed").ok().and_then(|a| a.read_scalar::<i64>().ok()).map(|s| s as u64);
        episodes.push(Episode {
            observations: obs,
            actions: act.into_iter().map(|v| v as f32).collect(),
            rewards,
            terminations,
            truncations,
            seed,
        });
    }
    let env_id = file
        .parent()
        .map(|d| d.join("metadata.json"))
        .and_then(|m| std::fs::read_to_string(m).ok())
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&python_json(&t)).ok())
        .and_then(|v| v.get("env_id").and_then(|e| e.as_str()).map(str::to_string))
        .filter(|s| !s.is_empty());
    Ok(Dataset { obs_dim: obs_dim.unwrap_or(0), act_dim: act_dim.unwrap_or(0), episodes, env_id })
}

/// Python's `json` output as strict JSON: its bare `Infinity`, `-Infinity` and `NaN` (the
/// bounds of an unbounded Box) become `null`. Only outside strings: an id or a description that
/// holds the word keeps it.
fn python_json(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let (mut in_string, mut escaped) = (false, false);
    let mut rest = text;
    while let Some(c) = rest.chars().next() {
        if in_string {
            (escaped, in_string) = match (escaped, c) {
                (true, _) => (false, true),
                (false, '\\') => (true, true),
                (false, '"') => (false, false),
                _ => (false, true),
            };
        } else if c == '"' {
            in_string = true;
        } else if let Some(token) = ["-Infinity", "Infinity", "NaN"].into_iter().find(|t| rest.starts_with(t)) {
            out.push_str("null");
            rest = &rest[token.len()..];
            continue;
        }
        out.push(c);
        rest = &rest[c.len_utf8()..];
    }
    out
}

/// D4RL: flat arrays; episodes end at `terminals` or `timeouts`. Without `next_observations`
/// the final observation of an episode is unknown and its last step is dropped.
fn read_d4rl(h5: &hdf5::File, file: &Path) -> Result<Dataset, DatasetError> {
    let g: &hdf5::Group = h5;
    let (obs, oshape) = read_f64(g, file, "observations", "")?;
    let (act, ashape) = read_f64(g, file, "actions", "")?;
    let (rewards, _) = read_f64(g, file, "rewards", "")?;
    let terminals = read_flags(g, file, "terminals", "")?;
    // Older D4RL files have no `timeouts`: then no episode was cut by a time limit. One that is
    // there but unreadable is an error, not "never".
    let timeouts = match g.link_exists("timeouts") {
        true => read_flags(g, file, "timeouts", "")?,
        false => vec![false; rewards.len()],
    };
    let next = read_f64(g, file, "next_observations", "").ok();
    if let Some((_, nshape)) = &next
        && nshape != &oshape
    {
        return Err(DatasetError::Field {
            file: file.to_path_buf(),
            field: "next_observations".into(),
            what: format!("has shape {nshape:?}, observations {oshape:?}"),
        });
    }
    let (od, ad) = (columns(&oshape, file, "observations")?, columns(&ashape, file, "actions")?);
    let n = rewards.len();
    for (field, len) in
        [("observations", oshape[0]), ("actions", ashape[0]), ("terminals", terminals.len()), ("timeouts", timeouts.len())]
    {
        if len != n {
            return Err(DatasetError::Field {
                file: file.to_path_buf(),
                field: field.into(),
                what: format!("has {len} rows, rewards has {n}"),
            });
        }
    }
    let mut episodes = Vec::new();
    let mut start = 0;
    for i in 0..n {
        if !(terminals[i] || timeouts[i] || i + 1 == n) {
            continue;
        }
        let end = i + 1;
        let mut observations = obs[start * od..end * od].to_vec();
        let mut steps = end - start;
        match &next {
            Some((next, _)) => observations.extend_from_slice(&next[i * od..(i + 1) * od]),
            None if steps > 1 => steps -= 1,
            None => {
                start = end;
                continue;
            }
        }
        observations.truncate((steps + 1) * od);
        episodes.push(Episode {
            observations,
            actions: act[start * ad..(start + steps) * ad].iter().map(|&v| v as f32).collect(),
            rewards: rewards[start..start + steps].to_vec(),
            terminations: terminals[start..start + steps].to_vec(),
            truncations: (start..start + steps).map(|j| timeouts[j] || (j + 1 == n && !terminals[j])).collect(),
            seed: None,
        });
        start = end;
    }
    Ok(Dataset { obs_dim: od, act_dim: ad, episodes, env_id: None })
}

#[cfg(test)]
mod tests {
    use super::python_json;

    #[test]
    fn python_json_nulls_bare_infinities_and_keeps_strings() {
        let text = r#"{"env_id": "Infinity-v0", "note": "say \"NaN\" here", "low": [-Infinity, 0.5], "high": [Infinity, NaN]}"#;
        let v: serde_json::Value = serde_json::from_str(&python_json(text)).unwrap();
        assert_eq!(v["env_id"], "Infinity-v0");
        assert_eq!(v["note"], "say \"NaN\" here");
        assert_eq!(v["low"], serde_json::json!([null, 0.5]));
        assert_eq!(v["high"], serde_json::json!([null, null]));
    }
}
