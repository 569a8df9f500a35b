//! The clusterer: builds the cluster model that guides selective sampling.
//!
//! Where things happen: a cluster rebuild in [`build`] (draw the buffer, cut the dendrogram,
//! K-means, value the clusters), driven — when one is due, which version — by [`rebuild`]; the dendrogram and the `N_c` rule in [`linkage`]; how a
//! candidate is valued and the features weighted in [`valuation`]; the service that feeds
//! rebuilds from the actors' transitions and publishes the model in [`service`].

pub mod build;
pub mod flags;
pub mod linkage;
pub mod ratio;
pub mod rebuild;
pub mod service;
pub mod valuation;
