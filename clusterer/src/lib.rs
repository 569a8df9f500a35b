//! The clusterer: builds the cluster model that guides selective sampling.
//!
//! Where things happen: a cluster rebuild in [`build`] (draw the buffer, cut the dendrogram,
//! K-means, value the clusters), driven — when one is due, which version — by [`rebuild`]; the dendrogram and the `N_c` rule in [`linkage`]; how a
//! candidate is valued and the features weighted in [`valuation`]; the service that feeds
//! rebuilds from the actors' transitions and publishes the model in [`service`].
//!
//! A buffer's settings are checked before the first rebuild, so a run fails at its start:
//!
//! ```
//! use clusterer::build::{ClusterConfig, ConfigError};
//!
//! // The paper's 1:1:2 mix has an expert part, which needs an expert dataset.
//! let paper = ClusterConfig::default();
//! assert_eq!(paper.check(false), Err(ConfigError::NoExpertData("112".parse()?)));
//! paper.check(true)?;
//! let no_expert = ClusterConfig { ratio: "110".parse()?, ..paper };
//! no_expert.check(false)?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod build;
pub mod linkage;
pub mod ratio;
pub mod rebuild;
pub mod service;
pub mod valuation;
