//! Append-only CSV tables whose first column is the env step.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

pub struct CsvLog {
    path: PathBuf,
    file: File,
    columns: usize,
}

impl CsvLog {
    /// Creates `path` with `header`, or — when resuming — keeps its rows up to and including
    /// `keep_through` (rows after a checkpoint belong to a future the resumed run replaces).
    pub fn open(path: &Path, header: &[&str], keep_through: Option<u64>) -> anyhow::Result<Self> {
        let head = header.join(",");
        if let (Some(step), true) = (keep_through, path.exists()) {
            let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            // A last line without its newline was cut off mid-write by a crash: it is after the
            // checkpoint (rows are written before the checkpoint that covers them), so it goes.
            let complete = text.rfind('\n').map_or("", |end| &text[..end]);
            let mut kept = Vec::new();
            // A run from before columns were added keeps its rows, padded with empty cells.
            let mut pad = String::new();
            for (i, line) in complete.lines().enumerate() {
                if i == 0 {
                    if line != head {
                        match head.strip_prefix(line).filter(|rest| rest.starts_with(',')) {
                            Some(rest) => pad = ",".repeat(rest.matches(',').count()),
                            None => bail!("{}: header '{line}' differs from '{head}'", path.display()),
                        }
                    }
                    continue;
                }
                let first = line.split(',').next().unwrap_or("");
                let width = line.split(',').count() + pad.len();
                match first.parse::<u64>() {
                    Ok(s) if s <= step && width != header.len() => {
                        bail!("{} line {}: {width} values for {} columns", path.display(), i + 1, header.len())
                    }
                    Ok(s) if s <= step => kept.push(format!("{line}{pad}")),
                    Ok(_) => {}
                    Err(_) => bail!("{} line {}: first column '{first}' is not a step", path.display(), i + 1),
                }
            }
            let mut text = head.clone() + "\n";
            for l in kept {
                text.push_str(&l);
                text.push('\n');
            }
            // Replaced whole: a crash mid-rewrite must not leave the run's history truncated.
            crate::durable::write(path, text)?;
        } else {
            std::fs::write(path, head + "\n").with_context(|| format!("cannot create {}", path.display()))?;
        }
        let file = OpenOptions::new().append(true).open(path)?;
        Ok(Self { path: path.to_path_buf(), file, columns: header.len() })
    }

    pub fn row(&mut self, values: &[String]) -> anyhow::Result<()> {
        debug_assert_eq!(values.len(), self.columns);
        // One write of the whole line: `writeln!` makes two, and a crash between them would leave
        // a complete row without its newline, which readers cannot tell from a finished one.
        let line = values.join(",") + "\n";
        self.file.write_all(line.as_bytes()).with_context(|| format!("cannot write {}", self.path.display()))?;
        Ok(())
    }

    /// Puts the rows written so far on disk (before a checkpoint that covers them).
    pub fn sync(&self) -> anyhow::Result<()> {
        self.file.sync_data().with_context(|| format!("cannot sync {}", self.path.display()))
    }
}

/// Reads a CSV written by [`CsvLog`] as a header and rows of numbers; an empty cell (a value not
/// defined at that step) reads as NaN. A last line without its newline is a row still being
/// written (or cut off by a crash) and is left out; any other row of the wrong width or with a
/// cell that is not a number is an error naming the file and line.
pub fn read(path: &Path) -> anyhow::Result<(Vec<String>, Vec<Vec<f64>>)> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let complete = text.rfind('\n').map_or("", |end| &text[..end]);
    let mut lines = complete.lines();
    let header: Vec<String> = lines.next().unwrap_or("").split(',').map(str::to_string).collect();
    if header.iter().all(|h| h.is_empty()) {
        bail!("{}: no header line", path.display());
    }
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate() {
        let row = line
            .split(',')
            .map(|v| if v.is_empty() { Ok(f64::NAN) } else { v.parse::<f64>() })
            .collect::<Result<Vec<_>, _>>()
            .with_context(|| format!("{} line {}: not numbers", path.display(), i + 2))?;
        if row.len() != header.len() {
            bail!("{} line {}: {} values for {} columns", path.display(), i + 2, row.len(), header.len());
        }
        rows.push(row);
    }
    Ok((header, rows))
}

/// The positions of `names` in `header` (as [`read`] returns it), in that order, or an error
/// that names the file and the first column it lacks: a CSV of an older format or of another
/// tool is refused by name rather than read by position.
pub fn columns(path: &Path, header: &[String], names: &[&str]) -> anyhow::Result<Vec<usize>> {
    names
        .iter()
        .map(|name| header.iter().position(|h| h == name).with_context(|| format!("{}: no column `{name}`", path.display())))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resume_drops_rows_after_the_checkpoint() {
        let dir = std::env::temp_dir().join(format!("csv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("e.csv");
        let mut log = CsvLog::open(&p, &["step", "x"], None).unwrap();
        for s in [10, 20, 30] {
            log.row(&[s.to_string(), "1.5".into()]).unwrap();
        }
        drop(log);
        let mut log = CsvLog::open(&p, &["step", "x"], Some(20)).unwrap();
        log.row(&["25".into(), "2".into()]).unwrap();
        let (h, rows) = read(&p).unwrap();
        assert_eq!(h, vec!["step", "x"]);
        assert_eq!(rows, vec![vec![10.0, 1.5], vec![20.0, 1.5], vec![25.0, 2.0]]);
        assert!(CsvLog::open(&p, &["step", "y"], Some(20)).is_err(), "a foreign file is not overwritten");
        // A file from before a column was added resumes, its rows padded.
        drop(log);
        CsvLog::open(&p, &["step", "x", "z"], Some(20)).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "step,x,z\n10,1.5,\n20,1.5,\n");
    }

    #[test]
    fn torn_and_short_rows_are_named_or_dropped_never_a_panic() {
        let dir = std::env::temp_dir().join(format!("csv-torn-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("e.csv");
        // A crash cut the last row short: reading and resuming both leave it out.
        std::fs::write(&p, "step,x,y\n10,1,2\n20,,3\n3").unwrap();
        let (_, rows) = read(&p).unwrap();
        assert_eq!(rows.len(), 2);
        assert!(rows[1][1].is_nan(), "an empty cell is NaN");
        CsvLog::open(&p, &["step", "x", "y"], Some(30)).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "step,x,y\n10,1,2\n20,,3\n");
        // A short row inside the file is an error that names the line.
        std::fs::write(&p, "step,x,y\n10,1\n20,1,2\n").unwrap();
        let err = read(&p).unwrap_err().to_string();
        assert!(err.contains("line 2") && err.contains("2 values for 3 columns"), "{err}");
        let err = CsvLog::open(&p, &["step", "x", "y"], Some(30)).err().unwrap().to_string();
        assert!(err.contains("line 2"), "{err}");
        std::fs::write(&p, "").unwrap();
        assert!(read(&p).is_err());
    }

    /// Columns are found by name in any order; a missing one is named with the file.
    #[test]
    fn columns_are_found_by_name_or_named_missing() {
        let p = Path::new("runs/x/eval.csv");
        let header: Vec<String> = ["wall_s", "step", "return_mean"].map(String::from).into();
        assert_eq!(columns(p, &header, &["step", "return_mean", "wall_s"]).unwrap(), vec![1, 2, 0]);
        let err = columns(p, &header[..2], &["step", "return_mean"]).unwrap_err().to_string();
        assert!(err.contains("runs/x/eval.csv") && err.contains("`return_mean`"), "{err}");
    }
}
