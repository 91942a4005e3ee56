//! Plans from a compact subgraph: unseen-target reasoning (§IV-B.4), Greedy-TSPP over the
//! unvisited groups (§IV-B.3), and top-down grounding into object-level waypoints.
//!
//! This is the graph-score planner — the paper's "w/o LLM Reasoning" ablation and the
//! fallback when an LLM is slow, down or answers nonsense: φ(q, c) is a softmax of the
//! clusters' embedding similarity to the target instead of an LLM's likelihood.

use std::collections::{BTreeMap, BTreeSet};

use domain::Category;
use scenegraph::{cosine, Level, Node, Subgraph};
use serde::{Deserialize, Serialize};

use crate::tspp::{greedy, Candidate, TsppConfig};

/// Planner settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlannerConfig {
    pub tspp: TsppConfig,
    /// Temperature of the similarity softmax that stands in for φ(q, c). Default 0.05.
    pub prior_temperature: f32,
    /// Extra relevance the virtual node carries, times φ(q, c*). Default 0.5.
    pub virtual_bonus: f32,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        PlannerConfig { tspp: TsppConfig::default(), prior_temperature: 0.05, virtual_bonus: 0.5 }
    }
}

/// One grounded waypoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Waypoint {
    /// The object (or group, when none of its objects is in the subgraph); `None` for the virtual node.
    pub node: Option<u64>,
    pub position: [f32; 3],
    pub label: String,
    pub is_virtual: bool,
}

/// A plan: the regional order and its grounding.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub waypoints: Vec<Waypoint>,
    /// Group ids in visiting order (the virtual node as `None`).
    pub regions: Vec<Option<u64>>,
    /// φ(q, c) over the clusters considered, summing to 1; empty when the target is seen.
    pub prior: BTreeMap<u64, f32>,
    pub backend: String,
    pub llm_invocations: u32,
    /// D(c) of each group considered (the reasoning trace); empty for the heuristic.
    #[serde(default)]
    pub summaries: BTreeMap<u64, String>,
}

/// What a language model contributed to a plan; the default is none (the heuristic).
#[derive(Debug, Clone, Default)]
pub struct Priors {
    pub summaries: BTreeMap<u64, String>,
    /// Embeddings of the summaries, used as the group level of S_multi-level.
    pub summary_embeddings: BTreeMap<u64, Vec<f32>>,
    /// φ(q, c) over the groups; `None` falls back to the similarity prior.
    pub prior: Option<BTreeMap<u64, f32>>,
}

/// What a plan is asked for.
pub struct PlanRequest<'a> {
    pub target: Category,
    /// The target's text embedding (the graph's encoder).
    pub target_embedding: &'a [f32],
    pub subgraph: &'a Subgraph,
    pub agent: [f32; 3],
    /// Groups already visited; never planned again.
    pub visited: &'a BTreeSet<u64>,
}

/// φ(q, c) for each cluster: softmax of cos(f_c, q) / T.
pub fn similarity_prior(clusters: &[(u64, f32)], temperature: f32) -> BTreeMap<u64, f32> {
    let max = clusters.iter().map(|c| c.1).fold(f32::NEG_INFINITY, f32::max);
    let exps: Vec<(u64, f32)> = clusters.iter().map(|&(id, s)| (id, ((s - max) / temperature).exp())).collect();
    let z: f32 = exps.iter().map(|e| e.1).sum();
    exps.into_iter().map(|(id, e)| (id, e / z)).collect()
}

/// Plans with graph scores only.
pub fn heuristic_plan(req: &PlanRequest<'_>, cfg: &PlannerConfig) -> Plan {
    plan_with(req, cfg, &Priors::default())
}

/// Plans with whatever `priors` a language model supplied, graph scores for the rest.
pub fn plan_with(req: &PlanRequest<'_>, cfg: &PlannerConfig, priors: &Priors) -> Plan {
    let nodes: BTreeMap<u64, &Node> = req.subgraph.nodes.iter().map(|n| (n.node.id, &n.node)).collect();
    let q = req.target_embedding;
    let mut waypoints = Vec::new();
    // A seen target goes first: the nearest instance in the subgraph.
    let seen = nodes
        .values()
        .filter(|n| n.level == Level::Object && n.category == Some(req.target))
        .min_by(|a, b| dist(a.position, req.agent).total_cmp(&dist(b.position, req.agent)).then(a.id.cmp(&b.id)));
    if let Some(t) = seen {
        waypoints.push(Waypoint { node: Some(t.id), position: t.position, label: t.label.clone(), is_virtual: false });
    }
    let groups: Vec<&Node> = nodes.values().copied().filter(|n| n.level == Level::Group && !req.visited.contains(&n.id)).collect();
    let room_embedding = |n: &Node| n.parent.and_then(|p| nodes.get(&p)).map(|r| r.embedding.clone()).unwrap_or_default();
    let mut cands: Vec<Candidate> = groups
        .iter()
        .map(|g| {
            let group_level = priors.summary_embeddings.get(&g.id).cloned().unwrap_or_else(|| g.embedding.clone());
            Candidate { id: g.id, position: g.position, relevance: cosine(&g.embedding, q), levels: [g.embedding.clone(), group_level, room_embedding(g)] }
        })
        .collect();
    let mut prior = BTreeMap::new();
    if seen.is_none() && !groups.is_empty() {
        // Unseen-target reasoning: the most compatible cluster spawns a virtual node at its centroid.
        prior = match &priors.prior {
            Some(p) if !p.is_empty() => p.clone(),
            _ => similarity_prior(&cands.iter().map(|c| (c.id, c.relevance)).collect::<Vec<_>>(), cfg.prior_temperature),
        };
        let (&best, &phi) = prior.iter().max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(a.0))).expect("non-empty prior");
        let c = cands.iter().find(|c| c.id == best).expect("prior over candidates").clone();
        cands.push(Candidate { id: 0, relevance: c.relevance + cfg.virtual_bonus * phi, ..c });
    }
    let order = greedy(&cfg.tspp, req.agent, &cands);
    let mut regions = Vec::with_capacity(order.len());
    for i in order {
        let c = &cands[i];
        if c.id == 0 {
            regions.push(None);
            waypoints.push(Waypoint { node: None, position: c.position, label: format!("likely {}", req.target), is_virtual: true });
            continue;
        }
        regions.push(Some(c.id));
        // Top-down grounding: the group's most target-relevant object in the subgraph.
        let g = nodes[&c.id];
        let child = g
            .children
            .iter()
            .filter_map(|id| nodes.get(id))
            .max_by(|a, b| cosine(&a.embedding, q).total_cmp(&cosine(&b.embedding, q)).then(b.id.cmp(&a.id)));
        waypoints.push(match child {
            Some(o) => Waypoint { node: Some(o.id), position: o.position, label: o.label.clone(), is_virtual: false },
            None => Waypoint { node: Some(g.id), position: g.position, label: g.label.clone(), is_virtual: false },
        });
    }
    Plan { waypoints, regions, prior, backend: "heuristic".into(), llm_invocations: 0, summaries: BTreeMap::new() }
}

fn dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}
