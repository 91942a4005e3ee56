//! The paper's metrics, defined once (DESIGN.md §3): success, step SPL (the iTHOR-line
//! code's form), metric SPL (Anderson et al.), DTS, and the ALL / L≥5 / L≥5m buckets.

use domain::Episode;
use serde::{Deserialize, Serialize};

/// Shortest paths of at least this many states form the `L≥5` bucket (the baselines' code).
pub const LONG_STATES: u32 = 5;
/// Geodesic starts of at least this many metres form the `L≥5m` bucket (the paper's text).
pub const LONG_METRES: f32 = 5.0;

/// One finished episode's scores.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub episode: String,
    pub success: bool,
    /// Actions taken, Done included (p).
    pub steps: u32,
    /// Optimal actions to a success state plus one for Done (l).
    pub optimal_steps: u32,
    /// Geodesic metres from the start to the nearest success position.
    pub geodesic_m: f32,
    /// Metres travelled.
    pub path_m: f32,
    /// Geodesic metres from the final position to the nearest success position (0 on success).
    pub dts: f32,
    /// `S · l / max(l, p)`.
    pub spl: f32,
    /// `S · g / max(g, travelled)`.
    pub spl_metric: f32,
    /// Why a failed episode failed (the paper's §V-D modes); set by the evaluation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failure: Option<crate::failure::FailureMode>,
}

impl EpisodeMetrics {
    pub fn new(ep: &Episode, success: bool, steps: u32, path_m: f32, final_m: f32) -> Self {
        let l = ep.optimal_actions + 1;
        let s = if success { 1.0 } else { 0.0 };
        let spl = s * l as f32 / l.max(steps) as f32;
        let g = ep.geodesic_m;
        // A start already at a success position (only turning needed) has g = 0.
        let spl_metric = if g.max(path_m) > 0.0 { s * g / g.max(path_m) } else { s };
        EpisodeMetrics {
            episode: ep.id.clone(),
            success,
            steps,
            optimal_steps: l,
            geodesic_m: g,
            path_m,
            dts: if success { 0.0 } else { final_m },
            spl,
            spl_metric,
            failure: None,
        }
    }

    /// Optimal path of at least [`LONG_STATES`] states (start included).
    pub fn is_long(&self) -> bool {
        // optimal_steps counts Done; the path's states are its moves plus the start.
        self.optimal_steps >= LONG_STATES
    }

    pub fn is_long_m(&self) -> bool {
        self.geodesic_m >= LONG_METRES
    }
}

/// Which episodes a summary covers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bucket {
    All,
    Long,
    LongM,
}

/// Aggregates over a bucket, SR and SPL in percent as the paper prints them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub episodes: usize,
    pub sr: f64,
    pub spl: f64,
    pub spl_metric: f64,
    pub dts: f64,
    pub optimal_steps_mean: f64,
    pub steps_mean: f64,
    /// The Wilson 95 % interval of SR, in percent.
    pub sr_ci95: [f64; 2],
}

impl Summary {
    pub fn of(metrics: &[EpisodeMetrics], bucket: Bucket) -> Summary {
        let sel: Vec<&EpisodeMetrics> = metrics
            .iter()
            .filter(|m| match bucket {
                Bucket::All => true,
                Bucket::Long => m.is_long(),
                Bucket::LongM => m.is_long_m(),
            })
            .collect();
        let n = sel.len();
        let mean = |f: &dyn Fn(&EpisodeMetrics) -> f64| if n == 0 { 0.0 } else { sel.iter().map(|m| f(m)).sum::<f64>() / n as f64 };
        let r = |v: f64, d: i32| (v * 10f64.powi(d)).round() / 10f64.powi(d);
        Summary {
            episodes: n,
            sr: r(100.0 * mean(&|m| f64::from(u8::from(m.success))), 2),
            spl: r(100.0 * mean(&|m| m.spl as f64), 2),
            spl_metric: r(100.0 * mean(&|m| m.spl_metric as f64), 2),
            dts: r(mean(&|m| if m.dts.is_finite() { m.dts as f64 } else { 0.0 }), 3),
            optimal_steps_mean: r(mean(&|m| m.optimal_steps as f64), 2),
            steps_mean: r(mean(&|m| m.steps as f64), 2),
            sr_ci95: crate::prior::wilson95(sel.iter().filter(|m| m.success).count(), n).map(|p| r(100.0 * p, 2)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use domain::{Category, Pose, RoomType};

    fn ep(optimal: u32, g: f32) -> Episode {
        Episode {
            id: "e".into(),
            scene: "FloorPlan1".into(),
            room_type: RoomType::Kitchen,
            target: Category::Toaster,
            start: Pose { x: 1.0, z: 1.0, yaw: 0, pitch: 0 },
            t_max: 100,
            optimal_actions: optimal,
            geodesic_m: g,
            unseen: false,
        }
    }

    #[test]
    fn spl_counts_done_on_both_sides() {
        // 6 optimal actions + Done = 7; the agent took 10 including Done.
        let m = EpisodeMetrics::new(&ep(6, 1.5), true, 10, 3.0, 0.0);
        assert_eq!(m.optimal_steps, 7);
        assert!((m.spl - 0.7).abs() < 1e-6);
        assert!((m.spl_metric - 0.5).abs() < 1e-6);
        assert_eq!(m.dts, 0.0);
        // A perfect run scores exactly 1.
        let p = EpisodeMetrics::new(&ep(6, 1.5), true, 7, 1.5, 0.0);
        assert_eq!((p.spl, p.spl_metric), (1.0, 1.0));
    }

    #[test]
    fn failures_score_zero_and_keep_their_distance() {
        let m = EpisodeMetrics::new(&ep(6, 1.5), false, 100, 8.0, 2.25);
        assert_eq!((m.spl, m.spl_metric, m.dts), (0.0, 0.0, 2.25));
    }

    #[test]
    fn buckets_split_by_states_and_metres() {
        let a = EpisodeMetrics::new(&ep(3, 1.0), true, 4, 1.0, 0.0); // 4 states
        let b = EpisodeMetrics::new(&ep(4, 6.0), false, 9, 2.0, 3.0); // 5 states, 6 m
        assert!(!a.is_long() && b.is_long() && b.is_long_m() && !a.is_long_m());
        let all = Summary::of(&[a.clone(), b.clone()], Bucket::All);
        assert_eq!((all.episodes, all.sr, all.dts), (2, 50.0, 1.5));
        let long = Summary::of(&[a, b], Bucket::Long);
        assert_eq!((long.episodes, long.sr), (1, 0.0));
    }
}
