//! The retrieval-augmented compact subgraph (SAGE-Nav §IV-B.2).
//!
//! For an instruction embedding q: `s_v = cos(f_v, q) + γ · mean_{a ∈ ancestors(v)} cos(f_a, q)`,
//! boosted by the neighbourhood, `S(v) = (1 + β · mean_{u ∈ N(v)} s_u) · s_v`, and the
//! induced subgraph of the top-K nodes by S.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use crate::embed::cosine;
use crate::error::Result;
use crate::graph::{Edge, Node, NodeId, SceneGraph};

/// Subgraph retrieval settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SubgraphConfig {
    /// β, the neighbourhood boost. Default 0.5.
    pub beta: f32,
    /// γ, the weight of the ancestors' mean similarity (the hierarchical gain). Default 0.3.
    pub ancestor_gain: f32,
    /// K, nodes kept. Default 24.
    pub top_k: usize,
}

impl Default for SubgraphConfig {
    fn default() -> Self {
        SubgraphConfig { beta: 0.5, ancestor_gain: 0.3, top_k: 24 }
    }
}

/// A node of the subgraph with its scores.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScoredNode {
    pub node: Node,
    /// s_v.
    pub relevance: f32,
    /// S(v).
    pub score: f32,
}

/// The compact subgraph for one instruction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Subgraph {
    pub instruction: String,
    pub revision: u64,
    /// By score, highest first.
    pub nodes: Vec<ScoredNode>,
    pub edges: Vec<Edge>,
}

/// `s_v` for every node, given per-node cosine similarities to the instruction.
pub fn relevance(graph: &SceneGraph, sims: &BTreeMap<NodeId, f32>, gain: f32) -> BTreeMap<NodeId, f32> {
    sims.iter()
        .map(|(&id, &s)| {
            let anc = graph.ancestors(id);
            let g = if anc.is_empty() { 0.0 } else { anc.iter().map(|a| sims[a]).sum::<f32>() / anc.len() as f32 };
            (id, s + gain * g)
        })
        .collect()
}

/// `S(v) = (1 + β · mean_{u∈N(v)} s_u) · s_v`, N(v) the nodes joined to v by any edge.
pub fn boosted(rel: &BTreeMap<NodeId, f32>, edges: &[Edge], beta: f32) -> BTreeMap<NodeId, f32> {
    let mut nbrs: BTreeMap<NodeId, BTreeSet<NodeId>> = BTreeMap::new();
    for e in edges {
        nbrs.entry(e.from).or_default().insert(e.to);
        nbrs.entry(e.to).or_default().insert(e.from);
    }
    rel.iter()
        .map(|(&id, &s)| {
            let mean = match nbrs.get(&id) {
                Some(n) if !n.is_empty() => n.iter().map(|u| rel[u]).sum::<f32>() / n.len() as f32,
                _ => 0.0,
            };
            (id, (1.0 + beta * mean) * s)
        })
        .collect()
}

impl SceneGraph {
    /// The compact subgraph for `instruction` (a target category or free text).
    pub fn subgraph(&mut self, instruction: &str, cfg: &SubgraphConfig) -> Result<Subgraph> {
        if instruction.trim().is_empty() {
            return Err(crate::error::GraphError::invalid("instruction", "empty"));
        }
        self.refresh_rooms();
        let q = self.embedder().embed(instruction)?;
        let min = self.config().min_observations;
        let sims: BTreeMap<NodeId, f32> = self.nodes().map(|n| (n.id, cosine(&n.embedding, &q))).collect();
        let rel = relevance(self, &sims, cfg.ancestor_gain);
        let edges = self.edges();
        let score = boosted(&rel, &edges, cfg.beta);
        let mut ranked: Vec<(NodeId, f32)> = score.iter().filter(|(k, _)| self.node(**k).is_some_and(|n| n.is_confirmed(min))).map(|(&k, &v)| (k, v)).collect();
        ranked.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        ranked.truncate(cfg.top_k);
        let keep: BTreeSet<NodeId> = ranked.iter().map(|r| r.0).collect();
        let nodes = ranked
            .iter()
            .map(|&(id, s)| ScoredNode { node: self.node(id).expect("ranked node exists").clone(), relevance: rel[&id], score: s })
            .collect();
        let edges = edges.into_iter().filter(|e| keep.contains(&e.from) && keep.contains(&e.to)).collect();
        Ok(Subgraph { instruction: instruction.to_string(), revision: self.revision(), nodes, edges })
    }
}
