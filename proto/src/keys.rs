//! The key-expression layout, in one place. Every key lives under `ss/<run id>/`, so two runs
//! on one router never see each other's traffic (and the run id inside each frame is checked
//! again on receipt, see [`crate::wire`]).
//!
//! | key | who puts | who listens | body |
//! |---|---|---|---|
//! | `ss/<run>/transitions/<actor>` | actor | learner, clusterer | [`crate::wire::TransitionBatch`] |
//! | `ss/<run>/weights` | learner (also a queryable: the latest, for late joiners) | actors | [`crate::wire::PolicyWeights`] |
//! | `ss/<run>/cluster_model` | clusterer (also a queryable) | actors | [`crate::cluster::ClusterModel`] |
//! | `ss/<run>/ack/<actor>` | learner | that actor | [`crate::wire::Ack`] |
//! | `ss/<run>/heartbeat/<role>/<id>` | every process | anyone | [`crate::wire::Heartbeat`] |
//! | `ss/<run>/hello` | learner (queryable only) | actors and clusterer discovering the run id | [`crate::wire::Heartbeat`] |

use crate::wire::{Role, RunId};

pub fn transitions(run: RunId, actor: u32) -> String {
    format!("ss/{run}/transitions/{actor}")
}

/// Every actor's transitions.
pub fn all_transitions(run: RunId) -> String {
    format!("ss/{run}/transitions/*")
}

pub fn weights(run: RunId) -> String {
    format!("ss/{run}/weights")
}

pub fn cluster_model(run: RunId) -> String {
    format!("ss/{run}/cluster_model")
}

fn role_name(role: Role) -> &'static str {
    match role {
        Role::Learner => "learner",
        Role::Actor => "actor",
        Role::Clusterer => "clusterer",
    }
}

pub fn heartbeat(run: RunId, role: Role, id: u32) -> String {
    format!("ss/{run}/heartbeat/{}/{id}", role_name(role))
}

/// Every heartbeat of `role` (a subscription's key expression).
pub fn heartbeats(run: RunId, role: Role) -> String {
    format!("ss/{run}/heartbeat/{}/*", role_name(role))
}

pub fn ack(run: RunId, actor: u32) -> String {
    format!("ss/{run}/ack/{actor}")
}

pub fn hello(run: RunId) -> String {
    format!("ss/{run}/hello")
}

/// Every run's hello queryable: a process started without a run id asks this.
pub const ANY_HELLO: &str = "ss/*/hello";

/// Everything of one run (for the fault-injection tests and debugging subscribers).
/// What a key carries (its third segment: `transitions`, `weights`, …), for labelling
/// traffic; `other` for a key outside this layout.
pub fn kind_of(key: &str) -> &'static str {
    match key.split('/').nth(2) {
        Some("transitions") => "transitions",
        Some("weights") => "weights",
        Some("cluster_model") => "cluster_model",
        Some("heartbeat") => "heartbeat",
        Some("ack") => "ack",
        Some("hello") => "hello",
        _ => "other",
    }
}

pub fn everything(run: RunId) -> String {
    format!("ss/{run}/**")
}

#[cfg(test)]
mod tests;
