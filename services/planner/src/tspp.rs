//! Greedy-TSPP over high-level candidates (SAGE-Nav §IV-B.3, Eq. for W and v_next).
//!
//! `W(v_i, v_j) = λ_sem · S_multi-level(v_i, v_j) − λ_dist · D_geo(v_i, v_j)`. The paper
//! calls S_multi-level "a weighted sum of multi-level similarities" without the formula;
//! for W to steer toward the target at all it must see the target, so here
//! `S_multi-level(v_i, v_j) = w_target · cos(f_j, q) + Σ_l w_l · cos(f_i^(l), f_j^(l))`:
//! the next node's relevance to the instruction plus its coherence with the current node
//! at each level (the node itself, its group, its room — each level's summary embedding
//! where the planner wrote one). D_geo is straight-line floor distance: the planner sees
//! positions, not the occupancy map.

use serde::{Deserialize, Serialize};

/// Weights of W; documented defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TsppConfig {
    /// λ_sem. Default 1.0.
    pub lambda_sem: f32,
    /// λ_dist, per metre. Default 0.1 (10 m of travel outweighs a full unit of similarity).
    pub lambda_dist: f32,
    /// Weight of the next node's similarity to the instruction. Default 1.0.
    pub target_weight: f32,
    /// Level weights w_l for node, group and room coherence. Default 0.2, 0.2, 0.1.
    pub level_weights: [f32; 3],
}

impl Default for TsppConfig {
    fn default() -> Self {
        TsppConfig { lambda_sem: 1.0, lambda_dist: 0.1, target_weight: 1.0, level_weights: [0.2, 0.2, 0.1] }
    }
}

/// A node the path may visit.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    pub id: u64,
    pub position: [f32; 3],
    /// cos(f_j, q): relevance to the instruction.
    pub relevance: f32,
    /// Embeddings at the node, group and room levels (empty where absent).
    pub levels: [Vec<f32>; 3],
}

fn floor_distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// `W(from, to)`; `from = None` is the agent's position, which has no semantics.
pub fn weight(cfg: &TsppConfig, from: Option<&Candidate>, from_pos: [f32; 3], to: &Candidate) -> f32 {
    let mut s = cfg.target_weight * to.relevance;
    if let Some(f) = from {
        for l in 0..3 {
            if !f.levels[l].is_empty() && !to.levels[l].is_empty() {
                s += cfg.level_weights[l] * scenegraph::cosine(&f.levels[l], &to.levels[l]);
            }
        }
    }
    cfg.lambda_sem * s - cfg.lambda_dist * floor_distance(from_pos, to.position)
}

/// Total W along an order of candidate indices starting at the agent.
pub fn path_weight(cfg: &TsppConfig, start: [f32; 3], cands: &[Candidate], order: &[usize]) -> f32 {
    let mut total = 0.0;
    let (mut prev, mut pos): (Option<&Candidate>, [f32; 3]) = (None, start);
    for &i in order {
        total += weight(cfg, prev, pos, &cands[i]);
        prev = Some(&cands[i]);
        pos = cands[i].position;
    }
    total
}

/// Greedy-TSPP: from the agent, repeatedly the unvisited candidate maximising W(v_c, ·).
/// Ties go to the lower id, so the order is deterministic.
pub fn greedy(cfg: &TsppConfig, start: [f32; 3], cands: &[Candidate]) -> Vec<usize> {
    let mut left: Vec<usize> = (0..cands.len()).collect();
    let mut order = Vec::with_capacity(cands.len());
    let (mut prev, mut pos): (Option<usize>, [f32; 3]) = (None, start);
    while !left.is_empty() {
        let (k, _) = left
            .iter()
            .enumerate()
            .map(|(k, &i)| (k, weight(cfg, prev.map(|p| &cands[p]), pos, &cands[i])))
            .max_by(|a, b| a.1.total_cmp(&b.1).then(cands[left[b.0]].id.cmp(&cands[left[a.0]].id)))
            .expect("non-empty");
        let i = left.remove(k);
        order.push(i);
        prev = Some(i);
        pos = cands[i].position;
    }
    order
}

/// The order maximising total W, by dynamic programming over subsets (Held–Karp).
/// Exponential: for tests and for measuring greedy's gap, at most 14 candidates.
pub fn exact(cfg: &TsppConfig, start: [f32; 3], cands: &[Candidate]) -> Vec<usize> {
    let n = cands.len();
    assert!(n <= 14, "exact TSPP is for small instances");
    if n == 0 {
        return vec![];
    }
    let full = 1usize << n;
    let mut best = vec![f32::NEG_INFINITY; full * n];
    let mut back = vec![usize::MAX; full * n];
    for j in 0..n {
        best[(1 << j) * n + j] = weight(cfg, None, start, &cands[j]);
    }
    for mask in 1..full {
        for last in 0..n {
            let v = best[mask * n + last];
            if mask & (1 << last) == 0 || v == f32::NEG_INFINITY {
                continue;
            }
            for next in 0..n {
                if mask & (1 << next) != 0 {
                    continue;
                }
                let m2 = mask | (1 << next);
                let w = v + weight(cfg, Some(&cands[last]), cands[last].position, &cands[next]);
                if w > best[m2 * n + next] {
                    best[m2 * n + next] = w;
                    back[m2 * n + next] = last;
                }
            }
        }
    }
    let mut last = (0..n).max_by(|&a, &b| best[(full - 1) * n + a].total_cmp(&best[(full - 1) * n + b])).expect("n > 0");
    let (mut mask, mut order) = (full - 1, Vec::with_capacity(n));
    while last != usize::MAX {
        order.push(last);
        let prev = back[mask * n + last];
        mask &= !(1 << last);
        last = prev;
    }
    order.reverse();
    order
}
