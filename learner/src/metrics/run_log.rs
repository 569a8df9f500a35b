//! A run's tables, each row written to its CSV file and, for the columns that have a tag, to
//! TensorBoard, in one call: the numbers are named once and cannot disagree between the two.

use std::path::Path;

use super::csv::CsvLog;
use super::tensorboard::EventWriter;

/// One column after `step` and `wall_s`: its CSV name and, if it goes there, its TensorBoard tag.
#[derive(Clone, Copy, Debug)]
pub struct Column {
    pub name: &'static str,
    pub tag: Option<&'static str>,
}

const fn col(name: &'static str, tag: Option<&'static str>) -> Column {
    Column { name, tag }
}

/// A value and how the CSV writes it.
#[derive(Clone, Copy, Debug)]
pub enum Cell {
    Int(u64),
    /// Shortest form that reads back exactly.
    F64(f64),
    F32(f32),
    /// Rounded to this many decimals in the CSV (TensorBoard keeps the value).
    Fixed(f64, usize),
    /// Not defined at this step: an empty CSV cell and no TensorBoard point.
    Blank,
}

impl Cell {
    pub(crate) fn text(self) -> String {
        match self {
            Cell::Int(v) => v.to_string(),
            Cell::F64(v) => v.to_string(),
            Cell::F32(v) => v.to_string(),
            Cell::Fixed(v, d) => format!("{v:.d$}"),
            Cell::Blank => String::new(),
        }
    }

    fn value(self) -> Option<f64> {
        match self {
            Cell::Int(v) => Some(v as f64),
            Cell::F64(v) | Cell::Fixed(v, _) => Some(v),
            Cell::F32(v) => Some(v as f64),
            Cell::Blank => None,
        }
    }
}

/// The tables a training run writes (`<name>.csv` in the run folder).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Table {
    Eval,
    Episodes,
    Train,
    Selection,
}

pub const EVAL: [Column; 4] = [
    col("return_mean", Some("eval/return_mean")),
    col("return_std", Some("eval/return_std")),
    col("return_min", None),
    col("return_max", None),
];
pub const EPISODES: [Column; 2] = [col("return", Some("charts/episodic_return")), col("length", Some("charts/episodic_length"))];
pub const TRAIN: [Column; 7] = [
    col("q_loss", Some("losses/q_loss")),
    col("q_mean", Some("losses/q_mean")),
    col("policy_loss", Some("losses/policy_loss")),
    col("entropy", Some("losses/entropy")),
    col("alpha", Some("losses/alpha")),
    col("rejected_updates", Some("charts/rejected_updates")),
    col("steps_per_s", Some("charts/steps_per_s")),
];
pub const SELECTION: [Column; 12] = [
    col("n_clusters", None),
    col("rebuild_s", None),
    col("select_us", Some("select/select_us")),
    col("group_entropy", Some("select/group_entropy")),
    col("expert_fraction_top5", None),
    col("fallbacks", Some("select/fallbacks")),
    col("model_version", None),
    col("one_cluster_frac", Some("select/one_cluster_frac")),
    col("value_spread", Some("select/value_spread")),
    col("return_corr", Some("select/return_corr")),
    col("margin_corr", Some("select/margin_corr")),
    col("proposed_frac", Some("select/proposed_frac")),
];

impl Table {
    pub fn file(self) -> &'static str {
        match self {
            Table::Eval => "eval.csv",
            Table::Episodes => "episodes.csv",
            Table::Train => "train.csv",
            Table::Selection => "selection.csv",
        }
    }

    pub fn columns(self) -> &'static [Column] {
        match self {
            Table::Eval => &EVAL,
            Table::Episodes => &EPISODES,
            Table::Train => &TRAIN,
            Table::Selection => &SELECTION,
        }
    }

    /// The CSV header: `step`, `wall_s`, then the columns.
    pub fn header(self) -> Vec<&'static str> {
        ["step", "wall_s"].into_iter().chain(self.columns().iter().map(|c| c.name)).collect()
    }
}

pub struct RunLog {
    tables: Vec<(Table, CsvLog)>,
    tb: EventWriter,
}

impl RunLog {
    /// Opens `tables` in `out` (and a new TensorBoard file in `out/tb`); `keep_through` as in
    /// [`CsvLog::open`], for a resumed run.
    pub fn open(out: &Path, tables: &[Table], keep_through: Option<u64>) -> anyhow::Result<Self> {
        let tables = tables
            .iter()
            .map(|&t| Ok((t, CsvLog::open(&out.join(t.file()), &t.header(), keep_through)?)))
            .collect::<anyhow::Result<_>>()?;
        Ok(Self { tables, tb: EventWriter::create(&out.join("tb"))? })
    }

    /// Opens `table` in `out` for a run that only now knows it has one (a new file).
    pub fn add(&mut self, out: &Path, table: Table) -> anyhow::Result<()> {
        if self.tables.iter().all(|(t, _)| *t != table) {
            self.tables.push((table, CsvLog::open(&out.join(table.file()), &table.header(), None)?));
        }
        Ok(())
    }

    /// One row of `table` at `step`: `cells` in the order of its columns.
    pub fn row(&mut self, table: Table, step: u64, wall_s: f64, cells: &[Cell]) -> anyhow::Result<()> {
        let columns = table.columns();
        anyhow::ensure!(cells.len() == columns.len(), "{}: {} cells for {} columns", table.file(), cells.len(), columns.len());
        let csv = self
            .tables
            .iter_mut()
            .find(|(t, _)| *t == table)
            .map(|(_, log)| log)
            .ok_or_else(|| anyhow::anyhow!("{} was not opened for this run", table.file()))?;
        let mut text = vec![step.to_string(), format!("{wall_s:.3}")];
        text.extend(cells.iter().map(|c| c.text()));
        csv.row(&text)?;
        let scalars: Vec<(&str, f64)> = columns.iter().zip(cells).filter_map(|(c, v)| Some((c.tag?, v.value()?))).collect();
        if !scalars.is_empty() {
            self.tb.scalars(step, &scalars)?;
        }
        Ok(())
    }

    /// TensorBoard-only scalars (what has no table: the rebuilds' own numbers).
    pub fn scalars(&mut self, step: u64, values: &[(&str, f64)]) -> anyhow::Result<()> {
        self.tb.scalars(step, values)
    }

    pub fn flush(&mut self) -> anyhow::Result<()> {
        self.tb.flush()
    }

    /// Every table's rows and TensorBoard's events on disk: a checkpoint is written after the
    /// rows it covers, and must not outlive them through a power cut.
    pub fn sync(&mut self) -> anyhow::Result<()> {
        self.tb.sync()?;
        self.tables.iter().try_for_each(|(_, csv)| csv.sync())
    }
}
