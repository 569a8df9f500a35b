//! The clustering-buffer flags, shared by `clusterer` and `learner train`: one name, one parser
//! and one default for each, wherever it is given.

use std::num::NonZeroU64;

use serde::Serialize;

use crate::build::{ClusterConfig, DEFAULT_CLUSTER_EVERY};
use crate::linkage::{ClusterCount, Linkage};
use crate::ratio::Ratio;
use crate::valuation::{ActionWeight, Valuation};

/// Every flag is optional: an unset one keeps the value underneath (the defaults for the
/// clusterer, the config file and preset for the learner, which reads these under the same
/// names as its TOML keys).
#[derive(Clone, Debug, Default, clap::Args, Serialize)]
pub struct ClusterArgs {
    /// Env steps between cluster rebuilds (global steps, over all actors, for the clusterer).
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cluster_every: Option<NonZeroU64>,
    /// Members of the clustering buffer.
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cluster_size: Option<usize>,
    /// on:off:expert mix of the clustering buffer, e.g. 112, 211, 110.
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ratio: Option<Ratio>,
    /// The on-policy part is drawn from this many latest transitions.
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub on_policy_degree: Option<usize>,
    #[arg(long, value_enum)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub linkage: Option<Linkage>,
    /// largest-gap:MIN:MAX, threshold:HEIGHT or fixed:N.
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cluster_count: Option<ClusterCount>,
    /// Z-score the clustering buffer before clustering (true/false).
    #[arg(long, action = clap::ArgAction::Set)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub standardize: Option<bool>,
    /// The action block's share of the clustering distance, in (0, 1) (e.g. 0.5); unset: its
    /// natural share after z-scoring.
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action_weight: Option<ActionWeight>,
    /// A candidate's value: cluster (its cluster's mean η, the paper), knn:K (the mean η of
    /// its K nearest clustering-buffer members) or expert-knn:K (minus its mean distance to the
    /// K nearest expert members).
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub valuation: Option<Valuation>,
}

impl ClusterArgs {
    /// `base` with the flags that were given.
    pub fn over(&self, base: ClusterConfig) -> ClusterConfig {
        ClusterConfig {
            size: self.cluster_size.unwrap_or(base.size),
            ratio: self.ratio.unwrap_or(base.ratio),
            on_policy_degree: self.on_policy_degree.unwrap_or(base.on_policy_degree),
            linkage: self.linkage.unwrap_or(base.linkage),
            count: self.cluster_count.unwrap_or(base.count),
            standardize: self.standardize.unwrap_or(base.standardize),
            kmeans_iters: base.kmeans_iters,
            action_weight: self.action_weight.or(base.action_weight),
            valuation: self.valuation.unwrap_or(base.valuation),
        }
    }

    pub fn cluster_every_or_default(&self) -> NonZeroU64 {
        self.cluster_every.unwrap_or(const { NonZeroU64::new(DEFAULT_CLUSTER_EVERY).expect("the default is positive") })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        cluster: ClusterArgs,
    }

    #[test]
    fn flags_parse_into_typed_values_and_fill_in_over_the_base() {
        let cli = Cli::try_parse_from(["x", "--ratio", "211", "--cluster-count", "fixed:7", "--valuation", "knn:5"]).unwrap();
        let cfg = cli.cluster.over(ClusterConfig::default());
        assert_eq!(cfg.ratio, "211".parse().unwrap());
        assert_eq!(cfg.count, ClusterCount::Fixed { n: 7 });
        assert_eq!(cfg.valuation, Valuation::Knn(5));
        assert_eq!(cfg.size, ClusterConfig::default().size);
        assert_eq!(cli.cluster.cluster_every_or_default().get(), DEFAULT_CLUSTER_EVERY);
    }

    #[test]
    fn bad_values_are_refused_with_the_flag_named() {
        for (flag, value) in [
            ("--cluster-every", "0"),
            ("--ratio", "000"),
            ("--ratio", "1x2"),
            ("--cluster-count", "fixed:"),
            ("--action-weight", "1.5"),
            ("--valuation", "knn:x"),
        ] {
            let err = Cli::try_parse_from(["x", flag, value]).err().unwrap_or_else(|| panic!("{flag} {value} was accepted"));
            assert!(err.to_string().contains(flag), "{flag} {value}: {err}");
        }
    }

    #[test]
    fn the_flags_serialise_to_the_learners_toml_keys() {
        let cli = Cli::try_parse_from(["x", "--ratio", "1:1:2", "--cluster-every", "500", "--standardize", "false"]).unwrap();
        let table = toml::Table::try_from(&cli.cluster).unwrap();
        assert_eq!(table.get("ratio").and_then(|v| v.as_str()), Some("112"));
        assert_eq!(table.get("cluster_every").and_then(|v| v.as_integer()), Some(500));
        assert_eq!(table.get("standardize").and_then(|v| v.as_bool()), Some(false));
        assert_eq!(table.len(), 3, "unset flags are left out: {table:?}");
    }
}
