//! The actor's side of the samples-per-insert limiter: transitions go out in numbered batches,
//! and at most `window` of them may be unacknowledged before the actor waits for the learner.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use proto::Transition;
use proto::bus::{self, Queue, Sender, Session};
use proto::keys;
use proto::telemetry as tm;
use proto::wire::{Body, EpisodeReport, RunId, TransitionBatch};

use crate::diagnostics::ChoiceStats;

pub struct BatchWriter {
    sender: Sender,
    acks: Queue,
    run: RunId,
    actor_id: u32,
    batch_size: usize,
    window: u64,
    /// After this long without an acknowledgement the unacknowledged batches count as lost.
    ack_timeout: Duration,
    seq: u64,
    acked: u64,
    dropped: u64,
    ack_timeouts: u64,
    transitions: Vec<Transition>,
    episodes: Vec<EpisodeReport>,
    /// The policy version of the batch's first transition.
    version: Option<u64>,
    /// A selecting actor's count of its choices, sent (and started again) with every batch.
    choices: Option<ChoiceStats>,
}

/// What a writer did, for the actor's summary.
#[derive(Clone, Copy, Debug, Default)]
pub struct WriterStats {
    pub batches_sent: u64,
    pub dropped_batches: u64,
    pub ack_timeouts: u64,
}

impl BatchWriter {
    pub fn new(
        session: &Session,
        run: RunId,
        actor_id: u32,
        batch_size: usize,
        window: u64,
        ack_timeout: Duration,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(batch_size > 0 && window > 0, "--batch and --window must be at least 1");
        Ok(Self {
            sender: Sender::new(session, run, keys::transitions(run, actor_id)),
            acks: bus::queue(session, &keys::ack(run, actor_id), 1024)?,
            run,
            actor_id,
            batch_size,
            window,
            ack_timeout,
            seq: 0,
            acked: 0,
            dropped: 0,
            ack_timeouts: 0,
            transitions: Vec::with_capacity(batch_size),
            episodes: Vec::new(),
            version: None,
            choices: None,
        })
    }

    /// Batches carry the account of the actor's choices that `choices` keeps.
    pub fn counting(mut self, choices: ChoiceStats) -> Self {
        self.choices = Some(choices);
        self
    }

    /// Where the actor counts its choices, if it selects.
    pub fn choices(&mut self) -> Option<&mut ChoiceStats> {
        self.choices.as_mut()
    }

    pub fn stats(&self) -> WriterStats {
        WriterStats { batches_sent: self.seq, dropped_batches: self.dropped, ack_timeouts: self.ack_timeouts }
    }

    /// Adds one step's transitions, taken with policy `version`; a full batch is sent, and then
    /// the writer waits (until `stop`) while the window is full. `env_steps`: this actor's total.
    pub fn push(
        &mut self,
        transitions: Vec<Transition>,
        episodes: impl IntoIterator<Item = EpisodeReport>,
        version: u64,
        env_steps: u64,
        stop: &AtomicBool,
    ) -> anyhow::Result<()> {
        self.version.get_or_insert(version);
        self.transitions.extend(transitions);
        self.episodes.extend(episodes);
        if self.transitions.len() < self.batch_size {
            return Ok(());
        }
        self.send(env_steps);
        self.wait_for_window(stop)
    }

    /// Sends what is left of a batch, which an actor stopping mid-batch (`--max-steps`, a
    /// signal) would otherwise lose, and waits up to `grace` for the learner to acknowledge
    /// everything sent, so that the session does not close on batches still in flight.
    pub fn finish(&mut self, env_steps: u64, grace: Duration) -> anyhow::Result<()> {
        if !self.transitions.is_empty() || !self.episodes.is_empty() {
            self.send(env_steps);
        }
        let waited = Instant::now();
        while self.acked < self.seq && waited.elapsed() < grace {
            self.await_ack()?;
        }
        Ok(())
    }

    /// One acknowledgement, if it comes within 50 ms.
    fn await_ack(&mut self) -> anyhow::Result<()> {
        match self.acks.recv_timeout(Duration::from_millis(50)) {
            Ok(Some(sample)) => self.note_ack(&sample),
            Ok(None) => {}
            Err(e) => anyhow::bail!("ack subscriber closed: {e}"),
        }
        Ok(())
    }

    fn send(&mut self, env_steps: u64) {
        self.seq += 1;
        let body = Body::Transitions(TransitionBatch {
            actor_id: self.actor_id,
            seq: self.seq,
            // Always set here: the push that filled the batch set it.
            policy_version: self.version.take().unwrap_or(0),
            env_steps,
            transitions: std::mem::take(&mut self.transitions),
            episodes: std::mem::take(&mut self.episodes),
            selection: self.choices.as_mut().map(ChoiceStats::take),
        });
        if let Err(e) = self.sender.send(&body) {
            tracing::warn!("cannot send a batch: {e}");
        }
        metrics::counter!(tm::ACTOR_BATCHES).increment(1);
    }

    fn note_ack(&mut self, sample: &zenoh::sample::Sample) {
        if let Some(Body::Ack(a)) = bus::accept("ack", &bus::payload(sample), self.run) {
            self.acked = self.acked.max(a.seq.min(self.seq));
        }
    }

    /// The samples-per-insert window: wait for the learner to train on what it has.
    fn wait_for_window(&mut self, stop: &AtomicBool) -> anyhow::Result<()> {
        let waited = Instant::now();
        while self.seq - self.acked >= self.window && !stop.load(Ordering::Relaxed) {
            self.await_ack()?;
            if waited.elapsed() > self.ack_timeout {
                let lost = self.seq - self.acked;
                self.dropped += lost;
                self.ack_timeouts += 1;
                metrics::counter!(tm::ACTOR_ACK_TIMEOUTS).increment(1);
                metrics::counter!(tm::DROPPED, "key" => "transitions").increment(lost);
                if self.ack_timeouts.is_power_of_two() {
                    tracing::warn!(
                        lost,
                        total_dropped = self.dropped,
                        "no acknowledgement from the learner in {:.1} s; counting the batches as lost",
                        self.ack_timeout.as_secs_f64()
                    );
                }
                self.acked = self.seq;
            }
        }
        metrics::histogram!(tm::ACTOR_THROTTLED).record(waited.elapsed().as_secs_f64());
        // Acks that arrived while not waiting.
        while let Ok(Some(sample)) = self.acks.try_recv() {
            self.note_ack(&sample);
        }
        metrics::gauge!(tm::ACTOR_UNACKED).set((self.seq - self.acked) as f64);
        Ok(())
    }
}
