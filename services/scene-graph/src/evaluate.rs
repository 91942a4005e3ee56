//! How well the room level recovers the true rooms, scored against the simulator's
//! answer key (never shown to the graph).

use std::collections::{BTreeMap, BTreeSet};

use serde::Serialize;

use crate::graph::{Level, SceneGraph};

/// Room recovery of one graph.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RoomScores {
    /// Over top-level clusters, the share of member objects in the cluster's majority room.
    pub purity: f64,
    /// Over true rooms, the share of the room's objects in its majority cluster.
    pub coverage: f64,
    /// Object nodes over distinct ground-truth objects seen.
    pub node_count_ratio: f64,
    pub rooms_true: usize,
    pub rooms_found: usize,
    pub object_nodes: usize,
    pub objects_seen: usize,
}

/// Scores `graph` given each instance's true room and the set of instances ever seen.
pub fn score_rooms(graph: &mut SceneGraph, true_room: impl Fn(u32) -> Option<usize>, seen: &BTreeSet<u32>) -> RoomScores {
    graph.refresh_rooms();
    // (cluster, true room) counts of distinct instances behind the clusters' object nodes.
    let mut members: BTreeSet<(u64, usize, u32)> = BTreeSet::new();
    let rooms: Vec<u64> = graph.nodes().filter(|n| n.level == Level::Room).map(|n| n.id).collect();
    for &r in &rooms {
        for o in graph.room_objects(r) {
            let min = graph.config().min_observations;
            if let Some(i) = graph.node(o).filter(|n| n.is_confirmed(min)).and_then(|n| n.instance) {
                if let Some(t) = true_room(i) {
                    members.insert((r, t, i));
                }
            }
        }
    }
    let mut counts: BTreeMap<(u64, usize), usize> = BTreeMap::new();
    for &(r, t, _) in &members {
        *counts.entry((r, t)).or_default() += 1;
    }
    let ratio = |num: usize, den: usize| if den == 0 { 0.0 } else { num as f64 / den as f64 };
    let clusters: BTreeSet<u64> = counts.keys().map(|k| k.0).collect();
    let truths: BTreeSet<usize> = counts.keys().map(|k| k.1).collect();
    let total: usize = counts.values().sum();
    let pure: usize = clusters.iter().map(|c| counts.iter().filter(|(k, _)| k.0 == *c).map(|(_, v)| *v).max().unwrap_or(0)).sum();
    let covered: usize = truths.iter().map(|t| counts.iter().filter(|(k, _)| k.1 == *t).map(|(_, v)| *v).max().unwrap_or(0)).sum();
    // Coverage counts every seen object of a room, assigned to a cluster or not.
    let mut per_room: BTreeMap<usize, usize> = BTreeMap::new();
    for &i in seen {
        if let Some(t) = true_room(i) {
            *per_room.entry(t).or_default() += 1;
        }
    }
    let object_nodes = graph.confirmed_objects();
    RoomScores {
        purity: ratio(pure, total),
        coverage: ratio(covered, per_room.values().sum()),
        node_count_ratio: ratio(object_nodes, seen.len()),
        rooms_true: per_room.len(),
        rooms_found: rooms.len(),
        object_nodes,
        objects_seen: seen.len(),
    }
}
