//! The stop gate: the policy may say Done only where the agent's own perception backs it.
//!
//! Most of the learned policy's failures are Done said somewhere the target is not
//! (README *Results*: premature termination). The gate leaves every other decision to
//! the network: when Done is not backed, Done's probability is removed and the action
//! is chosen from the rest, greedily or by the same draw. "Backed" reads the sightings
//! behind F_v's reach channel ([`crate::target_reach`]): some detection like the target
//! (`max(cos, 0)⁴ ≥ min_reach`) whose visible surface is within `within_m` of the agent,
//! at most the success distance. The visible surface of a deep object lies nearer than
//! its centre, which the success test measures, so a `within_m` below 1.5 m asks the
//! agent to come a step closer (README *Results*: the stop distance).
//! It uses only what the agent perceives (noisy detections and depth) and its own map
//! of failed moves, never the simulator's ground truth, so it is part of the agent, not
//! of the evaluation.

use crate::input::{EgoMap, Sighting, REACH_M};
use domain::Action;
use serde::{Deserialize, Serialize};

/// Index of Done in the policy's logits ([`Action::ALL`]).
pub const DONE: usize = 5;

/// When Done may be taken.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum StopGate {
    /// Done whenever the policy chooses it (the paper's policy).
    Off,
    /// Done only when some sighting's relevance is at least `min_reach` and its visible
    /// surface lies within `within_m` of the agent, or within the success distance if
    /// the way ahead is blocked ([`StopEvidence`]).
    Reach {
        min_reach: f32,
        #[serde(default = "reach_m")]
        within_m: f32,
    },
}

fn reach_m() -> f32 {
    REACH_M
}

/// [`StopGate::tag`], which [`StopGate::parse`] reads back (so a gate can be a CLI default).
impl std::fmt::Display for StopGate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.tag())
    }
}

/// What the gate weighs at one step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StopEvidence {
    /// The detections within reach ([`crate::target_reach`]).
    pub sightings: Vec<Sighting>,
    /// A MoveAhead from here at this heading already failed (the agent's map marks the
    /// cell ahead blocked): the agent cannot come closer this way, so a sighting within
    /// the success distance backs Done. Without this, a gate asking for a closer stop
    /// turns the refused Done into a MoveAhead into the table, step after step.
    pub blocked_ahead: bool,
}

impl StopEvidence {
    /// The evidence at a step whose inputs hold `sightings` and the agent's `map`.
    pub fn new(sightings: Vec<Sighting>, map: &EgoMap) -> Self {
        StopEvidence { sightings, blocked_ahead: map.at(1, 0).is_some_and(|c| c.blocked) }
    }
}

impl StopGate {
    /// The reach a detection of the target category itself has is 1; a related
    /// category's (cosine ≈ 0.5) is about 0.06. Half way keeps only the target.
    pub const DEFAULT_MIN_REACH: f32 = 0.5;
    /// How near the visible surface must be, by default: half a grid step inside the
    /// success distance. The surface of a deep object lies nearer than its centre, and
    /// at 1.5 m most of the gate's failed Dones were one step short (README *Results*).
    /// Chosen on iTHOR val over 1.0–1.5 m.
    pub const DEFAULT_WITHIN_M: f32 = REACH_M - domain::GRID_STEP * 0.5;
    /// The gate `eval`, `train`, `up` and `bench loop` use unless told otherwise.
    pub const REACH: StopGate = StopGate::Reach { min_reach: Self::DEFAULT_MIN_REACH, within_m: Self::DEFAULT_WITHIN_M };

    /// Parses `off`, or `reach` with an optional `:<min reach 0..1>` and an optional
    /// `@<metres, 0..1.5>`: `reach`, `reach:0.3`, `reach@1.25`, `reach:0.3@1.25`.
    pub fn parse(s: &str) -> Result<StopGate, String> {
        let s = s.trim();
        let bad = || format!("expected off or reach[:<min reach 0..1>][@<metres 0..{REACH_M}>], got {s:?}");
        if s == "off" {
            return Ok(StopGate::Off);
        }
        let rest = s.strip_prefix("reach").ok_or_else(bad)?;
        let (reach, within) = match rest.split_once('@') {
            Some((r, w)) => (r, Some(w)),
            None => (rest, None),
        };
        let number = |v: &str, hi: f32| v.parse::<f32>().ok().filter(|v| v.is_finite() && (0.0..=hi).contains(v)).ok_or_else(bad);
        let min_reach = match reach {
            "" => Self::DEFAULT_MIN_REACH,
            r => number(r.strip_prefix(':').ok_or_else(bad)?, 1.0)?,
        };
        let within_m = within.map(|w| number(w, REACH_M)).transpose()?.unwrap_or(Self::DEFAULT_WITHIN_M);
        Ok(StopGate::Reach { min_reach, within_m })
    }

    /// `off` or `reach[:<v>]@<m>`, the inverse of [`Self::parse`]. The distance is
    /// always written: results from before it existed say plain `reach`, which then
    /// meant `reach@1.5`.
    pub fn tag(&self) -> String {
        match *self {
            StopGate::Off => "off".into(),
            StopGate::Reach { min_reach, within_m } if min_reach == Self::DEFAULT_MIN_REACH => format!("reach@{within_m}"),
            StopGate::Reach { min_reach, within_m } => format!("reach:{min_reach}@{within_m}"),
        }
    }

    /// Whether what the agent sees within reach backs a Done.
    pub fn allows_done(&self, evidence: &StopEvidence) -> bool {
        match *self {
            StopGate::Off => true,
            StopGate::Reach { min_reach, within_m } => {
                let within = if evidence.blocked_ahead { REACH_M } else { within_m };
                evidence.sightings.iter().any(|s| s.relevance >= min_reach && s.distance_m <= within)
            }
        }
    }

    /// The action chosen from the policy's `probs` over [`Action::ALL`]: the most
    /// probable (ties to the lowest index), or, with a uniform draw `u ∈ [0, 1)`, a
    /// sample ([`crate::sample_index`]). If that is Done and `evidence` does not back it,
    /// Done's probability is removed and the choice is made again from the rest: the
    /// next most probable, or a draw from the rest in proportion (the part of `u` that
    /// fell on Done, rescaled). `vetoed` says so.
    pub fn choose(&self, probs: &[f32], evidence: &StopEvidence, u: Option<f32>) -> Choice {
        let action = pick(probs, u);
        if action != DONE || self.allows_done(evidence) {
            return Choice { action, vetoed: false };
        }
        // u fell in Done's interval [before, before + p); where in it is a fresh draw.
        let before: f32 = probs[..DONE].iter().sum();
        let v = u.map(|u| ((u - before) / probs[DONE].max(f32::MIN_POSITIVE)).clamp(0.0, 1.0 - f32::EPSILON));
        Choice { action: without_done(probs, v), vetoed: true }
    }
}

/// The choice among every action but Done: the most probable, or, with a uniform draw
/// `u ∈ [0, 1)`, one drawn from the others in proportion to their probabilities.
pub fn without_done(probs: &[f32], u: Option<f32>) -> usize {
    let mut rest = probs.to_vec();
    rest[DONE] = 0.0;
    let a = pick(&rest, u.map(|u| u * rest.iter().sum::<f32>()));
    // A draw past the last non-zero probability (rounding) lands on the last one that is not Done.
    if a == DONE { (0..DONE).rev().find(|&i| rest[i] > 0.0).unwrap_or(0) } else { a }
}

/// The most probable action (ties to the lowest index), or, with a draw `u`, the one
/// [`crate::sample_index`] selects.
pub fn pick(probs: &[f32], u: Option<f32>) -> usize {
    match u {
        None => (0..probs.len()).fold(0, |best, i| if probs[i] > probs[best] { i } else { best }),
        Some(u) => crate::model::sample_index(probs, u),
    }
}

/// What [`StopGate::choose`] chose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Choice {
    pub action: usize,
    /// The policy chose Done and the gate turned it into `action`.
    pub vetoed: bool,
}

const _: () = assert!(matches!(Action::ALL[DONE], Action::Done));

#[cfg(test)]
mod tests {
    use super::*;

    const PROBS: [f32; 6] = [0.1, 0.2, 0.05, 0.05, 0.0, 0.6];

    fn seen(sightings: &[(f32, f32)]) -> StopEvidence {
        StopEvidence { sightings: sightings.iter().map(|&(relevance, distance_m)| Sighting { relevance, distance_m }).collect(), blocked_ahead: false }
    }

    #[test]
    fn done_unbacked_by_a_sighting_goes_to_the_best_other_action() {
        let gate = StopGate::parse("reach@1.5").unwrap();
        // A related category within reach does not back it.
        assert_eq!(gate.choose(&PROBS, &seen(&[(0.06, 1.0)]), None).action, 1);
        assert_eq!(StopGate::Off.choose(&PROBS, &seen(&[(0.06, 1.0)]), None).action, DONE);
        let mut evidence = seen(&[(0.06, 1.0), (1.0, 1.4)]);
        assert_eq!(gate.choose(&PROBS, &evidence, None).action, DONE);
        // A closer stop distance refuses the same sighting ...
        let near = StopGate::parse("reach@1.25").unwrap();
        assert_eq!(near, StopGate::Reach { min_reach: 0.5, within_m: 1.25 });
        assert!(near.choose(&PROBS, &evidence, None).vetoed);
        // ... unless the way ahead is blocked: then the success distance is enough.
        evidence.blocked_ahead = true;
        assert_eq!(near.choose(&PROBS, &evidence, None).action, DONE);
        assert!(near.choose(&PROBS, &seen(&[(1.0, 1.25)]), None).action == DONE);
    }

    #[test]
    fn the_way_ahead_is_blocked_when_the_agents_map_says_a_move_there_failed() {
        let mut map = EgoMap::default();
        assert!(!StopEvidence::new(Vec::new(), &map).blocked_ahead);
        let ahead = (crate::input::EGO_BEHIND + 1) * crate::input::EGO_SIDE + crate::input::EGO_SIDE / 2;
        map.0[ahead] = 0b100;
        assert_eq!(map.at(1, 0).map(|c| c.blocked), Some(true));
        assert!(StopEvidence::new(Vec::new(), &map).blocked_ahead);
    }

    #[test]
    fn a_gated_sample_never_draws_done_and_keeps_the_others_in_proportion() {
        let gate = StopGate::REACH;
        let none = StopEvidence::default();
        let n = 10_000;
        let mut counts = [0usize; 6];
        for k in 0..n {
            let c = gate.choose(&PROBS, &none, Some((k as f32 + 0.5) / n as f32));
            assert_eq!(c.vetoed, StopGate::Off.choose(&PROBS, &none, Some((k as f32 + 0.5) / n as f32)).action == DONE);
            counts[c.action] += 1;
        }
        assert_eq!(counts[DONE], 0);
        assert_eq!(counts[4], 0, "zero probability is never drawn");
        // The rest in the ratio 0.1 : 0.2 : 0.05 : 0.05 of their total 0.4.
        for (i, want) in [(0, 0.25), (1, 0.5), (2, 0.125), (3, 0.125)] {
            let got = counts[i] as f32 / n as f32;
            assert!((got - want).abs() < 0.002, "action {i}: {got} against {want}");
        }
        // Backed, the draw is the plain one.
        let backed = seen(&[(1.0, 0.5)]);
        assert_eq!(gate.choose(&PROBS, &backed, Some(0.99)).action, DONE);
        assert_eq!(gate.choose(&PROBS, &backed, Some(0.05)).action, 0);
    }

    #[test]
    fn without_done_draws_the_others_in_proportion_over_the_whole_draw() {
        assert_eq!(without_done(&PROBS, None), 1);
        let n = 10_000;
        let mut counts = [0usize; 6];
        for k in 0..n {
            counts[without_done(&PROBS, Some((k as f32 + 0.5) / n as f32))] += 1;
        }
        assert_eq!((counts[DONE], counts[4]), (0, 0));
        assert_eq!(counts[1], 5_000, "0.2 of the 0.4 left");
    }

    #[test]
    fn the_gate_parses_what_it_prints_and_names_the_flag_otherwise() {
        for s in ["off", "reach@1.375", "reach:0.3@1.375", "reach@1.25", "reach:0.3@1", "reach@1.5"] {
            assert_eq!(StopGate::parse(s).unwrap().tag(), s);
            // Display prints the tag, so a gate can be a flag's default.
            assert_eq!(StopGate::parse(&StopGate::parse(s).unwrap().to_string()).unwrap(), StopGate::parse(s).unwrap());
        }
        assert_eq!(StopGate::parse("reach").unwrap(), StopGate::REACH);
        assert_eq!(StopGate::parse("reach:0.5@1.375").unwrap(), StopGate::REACH);
        assert_eq!(StopGate::parse("reach:0.3").unwrap(), StopGate::Reach { min_reach: 0.3, within_m: 1.375 });
        for bad in ["on", "reach:", "reach:2", "reach:NaN", "reach@", "reach@2", "reach@-1", "reachy", "reach:0.3@x"] {
            // clap puts the flag's name (--stop-gate, --eager-stop) before this.
            assert!(StopGate::parse(bad).unwrap_err().starts_with("expected off or reach"), "{bad}");
        }
    }
}
