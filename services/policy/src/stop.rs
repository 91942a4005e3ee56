//! The stop gate: the policy may say Done only where the agent's own perception backs it.
//!
//! Most of the learned policy's failures are Done said somewhere the target is not
//! (README *Results*: premature termination). The gate leaves every other decision to
//! the network: when Done is not backed, Done's probability is removed and the action
//! is chosen from the rest, greedily or by the same draw. "Backed" reads the reach
//! channel of F_v ([`crate::target_reach`]): some cell shows a detection like the target
//! (`max(cos, 0)⁴ ≥ min_reach`) whose visible surface is within the success distance.
//! It uses only what the agent perceives (noisy detections and depth), never the
//! simulator's ground truth, so it is part of the agent, not of the evaluation.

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
    /// Done only when some cell's reach is at least `min_reach`.
    Reach { min_reach: f32 },
}

impl StopGate {
    /// The reach a detection of the target category itself has is 1; a related
    /// category's (cosine ≈ 0.5) is about 0.06. Half way keeps only the target.
    pub const DEFAULT_MIN_REACH: f32 = 0.5;
    /// The gate `eval`, `train`, `up` and `bench loop` use unless told otherwise.
    pub const REACH: StopGate = StopGate::Reach { min_reach: Self::DEFAULT_MIN_REACH };

    /// Parses `off` or `reach` (at [`Self::DEFAULT_MIN_REACH`]) or `reach:0.3`.
    pub fn parse(s: &str) -> Result<StopGate, String> {
        match s.trim() {
            "off" => Ok(StopGate::Off),
            "reach" => Ok(Self::REACH),
            other => match other.strip_prefix("reach:").map(str::parse::<f32>) {
                Some(Ok(v)) if v.is_finite() && (0.0..=1.0).contains(&v) => Ok(StopGate::Reach { min_reach: v }),
                _ => Err(format!("--stop-gate: expected off, reach or reach:<0..1>, got {other:?}")),
            },
        }
    }

    /// `off`, `reach` or `reach:<v>`: the inverse of [`Self::parse`].
    pub fn tag(&self) -> String {
        match *self {
            StopGate::Off => "off".into(),
            StopGate::Reach { min_reach } if min_reach == Self::DEFAULT_MIN_REACH => "reach".into(),
            StopGate::Reach { min_reach } => format!("reach:{min_reach}"),
        }
    }

    /// Whether the perception in `reach` (one value per F_v cell) backs a Done.
    pub fn allows_done(&self, reach: &[f32]) -> bool {
        match *self {
            StopGate::Off => true,
            StopGate::Reach { min_reach } => reach.iter().any(|&r| r >= min_reach),
        }
    }

    /// The action chosen from the policy's `probs` over [`Action::ALL`]: the most
    /// probable (ties to the lowest index), or, with a uniform draw `u ∈ [0, 1)`, a
    /// sample ([`crate::sample_index`]). If that is Done and `reach` does not back it,
    /// Done's probability is removed and the choice is made again from the rest: the
    /// next most probable, or a draw from the rest in proportion (the part of `u` that
    /// fell on Done, rescaled). `vetoed` says so.
    pub fn choose(&self, probs: &[f32], reach: &[f32], u: Option<f32>) -> Choice {
        let action = pick(probs, u);
        if action != DONE || self.allows_done(reach) {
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

    #[test]
    fn done_unbacked_by_reach_goes_to_the_best_other_action() {
        let gate = StopGate::Reach { min_reach: 0.5 };
        let mut reach = vec![0.0f32; 49];
        reach[3] = 0.06; // a related category within reach does not back it
        assert_eq!(gate.choose(&PROBS, &reach, None).action, 1);
        assert_eq!(StopGate::Off.choose(&PROBS, &reach, None).action, DONE);
        reach[20] = 1.0;
        assert_eq!(gate.choose(&PROBS, &reach, None).action, DONE);
    }

    #[test]
    fn a_gated_sample_never_draws_done_and_keeps_the_others_in_proportion() {
        let gate = StopGate::Reach { min_reach: 0.5 };
        let reach = [0.0f32; 49];
        let n = 10_000;
        let mut counts = [0usize; 6];
        for k in 0..n {
            let c = gate.choose(&PROBS, &reach, Some((k as f32 + 0.5) / n as f32));
            assert_eq!(c.vetoed, StopGate::Off.choose(&PROBS, &reach, Some((k as f32 + 0.5) / n as f32)).action == DONE);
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
        let backed = [1.0f32; 49];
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
        for s in ["off", "reach", "reach:0.3"] {
            assert_eq!(StopGate::parse(s).unwrap().tag(), s);
        }
        for bad in ["on", "reach:", "reach:2", "reach:NaN"] {
            assert!(StopGate::parse(bad).unwrap_err().contains("--stop-gate"), "{bad}");
        }
    }
}
