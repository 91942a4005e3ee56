//! The hierarchical scene graph (SAGE-Nav §IV-B.1), built incrementally.
//!
//! Nodes `v_i = (L_i, p_i, f_i, l_i, D_i)`: level 0 objects, level 1 functional groups,
//! level 2 rooms. A detection updates the object node of the same category whose
//! position or footprint it matches, or creates one. A new object joins the functional
//! group maximising `S_ij = (1−α)·exp(−d²/2σ²) + α·cos(f_i, f_j)` among groups within the
//! merge distance, if that reaches the merge threshold; otherwise it founds a new group.
//! Group positions and embeddings are online averages of their members. Rooms come from
//! the observations' geometry (`rooms.rs`), and a group that straddles rooms is split
//! along them. A group or room summary `D_k` is marked stale when its embedding drifts
//! from the one the summary was written for.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use domain::{Category, FloorScan, Pose};
use rstar::primitives::GeomWithData;
use rstar::RTree;
use serde::{Deserialize, Serialize};

use crate::embed::{cosine, Embedder};
use crate::error::{GraphError, Result};
use crate::perception::ObjectDetection;
use crate::rooms::{RoomConfig, RoomMap, Segmentation};

pub type NodeId = u64;

/// Hierarchy level.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Level {
    Object = 0,
    Group = 1,
    Room = 2,
}

impl Level {
    pub const ALL: [Level; 3] = [Level::Object, Level::Group, Level::Room];
}

/// Edge relation types, as the R-GCN consumes them (one weight matrix each).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Relation {
    /// Same level, closer than the level's edge distance; carries the distance.
    Near,
    /// From a node to its parent.
    ChildOf,
    /// From a node to each child.
    ParentOf,
}

impl Relation {
    pub const ALL: [Relation; 3] = [Relation::Near, Relation::ChildOf, Relation::ParentOf];
    pub fn index(self) -> usize {
        self as usize
    }
}

/// Graph settings; every default is documented here and in the README.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraphConfig {
    /// α in S_ij, the semantic share. SAGE-Nav §V-A: 0.6.
    pub alpha: f32,
    /// Largest object–group distance considered for a merge, metres. SAGE-Nav §V-A: 2.0.
    pub merge_distance: f32,
    /// σ of the spatial Gaussian kernel, metres. Default 1.0.
    pub kernel_width: f32,
    /// Smallest S_ij that merges an object into a group. Default 0.5.
    pub merge_threshold: f32,
    /// A detection within this distance of a node of its category is that node, metres. Default 0.4.
    pub association_radius: f32,
    /// …or one whose floor footprint (padded 5 cm) covers this share of the smaller of the
    /// two footprints. Default 0.5: touching counter modules stay apart.
    pub association_overlap: f32,
    /// …provided their heights differ by less than this, metres, so an upper cabinet is not
    /// the one below it. Default 0.6.
    pub association_height: f32,
    /// Near edges per level (objects, groups, rooms), metres. Default 1.5, 3.0, 6.0.
    pub edge_distance: [f32; 3],
    /// A summary is stale once `1 − cos(f_now, f_at_summary)` exceeds this. Default 0.02.
    pub drift_threshold: f32,
    /// Detections before an object node is confirmed (kept from subgraphs and counts
    /// until then), so one-frame phantoms do not enter plans. Default 2.
    pub min_observations: u32,
    pub rooms: RoomConfig,
}

impl Default for GraphConfig {
    fn default() -> Self {
        GraphConfig {
            alpha: 0.6,
            merge_distance: 2.0,
            kernel_width: 1.0,
            merge_threshold: 0.5,
            association_radius: 0.4,
            association_overlap: 0.5,
            association_height: 0.6,
            edge_distance: [1.5, 3.0, 6.0],
            drift_threshold: 0.02,
            min_observations: 2,
            rooms: RoomConfig::default(),
        }
    }
}

/// A node of the graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Node {
    pub id: NodeId,
    pub level: Level,
    /// p_i: position, metres (mean of members for groups and rooms).
    pub position: [f32; 3],
    /// f_i: semantic embedding (mean of members for groups and rooms).
    pub embedding: Vec<f32>,
    /// l_i: label — the category for objects, the members' categories for groups.
    pub label: String,
    /// D_i: the planner's summary, if one was written.
    pub summary: Option<String>,
    /// Whether the summary is missing or has drifted.
    pub summary_stale: bool,
    pub parent: Option<NodeId>,
    pub children: Vec<NodeId>,
    /// Objects: category and detection count.
    pub category: Option<Category>,
    pub observations: u32,
    /// Objects: floor footprint `[x0, z0, x1, z1]`.
    pub extent: [f32; 4],
    /// Objects: where the agent stood when it first saw the object.
    pub seen_from: [f32; 2],
    /// Evaluation only: the simulator instance of the first detection (never read by the graph).
    pub instance: Option<u32>,
    /// Objects: detections per reported category; the node's category is the majority.
    pub votes: BTreeMap<Category, u32>,
    #[serde(skip)]
    pub(crate) summary_ref: Option<Vec<f32>>,
}

impl Node {
    /// Whether an object node has been detected often enough to trust.
    pub fn is_confirmed(&self, min_observations: u32) -> bool {
        self.level != Level::Object || self.observations >= min_observations
    }
}

/// An edge of the graph.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Edge {
    pub from: NodeId,
    pub to: NodeId,
    pub relation: Relation,
    /// Metric distance between the endpoints' positions.
    pub distance: f32,
}

/// What one integration changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct IntegrateReport {
    pub revision: u64,
    pub created: u32,
    pub updated: u32,
}

type Point = GeomWithData<[f32; 2], NodeId>;

/// An incrementally built hierarchical scene graph.
pub struct SceneGraph {
    config: GraphConfig,
    embedder: Arc<dyn Embedder>,
    nodes: BTreeMap<NodeId, Node>,
    next_id: NodeId,
    objects: RTree<Point>,
    groups: RTree<Point>,
    /// Per group: Σ positions, Σ embeddings (for exact online means).
    sums: HashMap<NodeId, ([f64; 3], Vec<f32>)>,
    map: RoomMap,
    rooms_dirty: bool,
    /// The map's last segmentation, and whether the map has changed since. Segmenting
    /// is most of a room refresh, and most scans only see cells already known.
    segmentation: Arc<Segmentation>,
    map_changed: bool,
    /// Each object's probe point and the room found from it under `segmentation`: a
    /// walk is a function of the two, so it is walked again only when one changes.
    room_memo: HashMap<NodeId, ([f32; 2], Option<u32>)>,
    revision: u64,
}

fn xz(p: [f32; 3]) -> [f32; 2] {
    [p[0], p[2]]
}

fn dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Intersection over the smaller area of two floor rectangles, each padded by 5 cm so a
/// face seen edge-on still has an area.
pub fn overlap(a: [f32; 4], b: [f32; 4]) -> f32 {
    let pad = |r: [f32; 4]| [r[0] - 0.05, r[1] - 0.05, r[2] + 0.05, r[3] + 0.05];
    let (a, b) = (pad(a), pad(b));
    let ix = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let iz = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let area = |r: [f32; 4]| (r[2] - r[0]) * (r[3] - r[1]);
    ix * iz / area(a).min(area(b))
}

/// IoU of two floor rectangles `[x0, z0, x1, z1]`.
pub fn iou(a: [f32; 4], b: [f32; 4]) -> f32 {
    let ix = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let iz = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = ix * iz;
    let area = |r: [f32; 4]| (r[2] - r[0]).max(0.0) * (r[3] - r[1]).max(0.0);
    let union = area(a) + area(b) - inter;
    if union <= 0.0 { 0.0 } else { inter / union }
}

impl SceneGraph {
    pub fn new(config: GraphConfig, embedder: Arc<dyn Embedder>) -> Self {
        let map = RoomMap::new(config.rooms.cell);
        SceneGraph {
            config,
            embedder,
            nodes: BTreeMap::new(),
            next_id: 1,
            objects: RTree::new(),
            groups: RTree::new(),
            sums: HashMap::new(),
            map,
            rooms_dirty: false,
            segmentation: Arc::new(Segmentation::default()),
            map_changed: true,
            room_memo: HashMap::new(),
            revision: 0,
        }
    }

    pub fn config(&self) -> &GraphConfig {
        &self.config
    }
    pub fn revision(&self) -> u64 {
        self.revision
    }
    pub fn node(&self, id: NodeId) -> Option<&Node> {
        self.nodes.get(&id)
    }
    pub fn nodes(&self) -> impl Iterator<Item = &Node> {
        self.nodes.values()
    }
    pub fn len(&self) -> usize {
        self.nodes.len()
    }
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }
    pub fn count(&self, level: Level) -> usize {
        self.nodes.values().filter(|n| n.level == level).count()
    }
    pub fn embedder(&self) -> &Arc<dyn Embedder> {
        &self.embedder
    }

    /// The merge score S_ij between an object at `p` with embedding `f` and a group.
    pub fn merge_score(&self, p: [f32; 3], f: &[f32], group: &Node) -> f32 {
        let d = dist(p, group.position);
        let s = self.config.kernel_width;
        let spatial = (-(d * d) / (2.0 * s * s)).exp();
        (1.0 - self.config.alpha) * spatial + self.config.alpha * cosine(f, &group.embedding)
    }

    fn new_node(&mut self, level: Level, position: [f32; 3], embedding: Vec<f32>, label: String) -> NodeId {
        let id = self.next_id;
        self.next_id += 1;
        self.nodes.insert(
            id,
            Node {
                id,
                level,
                position,
                embedding,
                label,
                summary: None,
                summary_stale: level != Level::Object,
                parent: None,
                children: vec![],
                category: None,
                observations: 0,
                extent: [position[0], position[2], position[0], position[2]],
                seen_from: [position[0], position[2]],
                instance: None,
                votes: BTreeMap::new(),
                summary_ref: None,
            },
        );
        id
    }

    /// Integrates one observation's detections and depth scan, taken from `pose`.
    /// Invalid input is rejected before anything changes.
    pub fn integrate(&mut self, pose: &Pose, detections: &[ObjectDetection], scan: &FloorScan) -> Result<IntegrateReport> {
        if !pose.x.is_finite() || !pose.z.is_finite() {
            return Err(GraphError::invalid("pose", "position is not finite"));
        }
        for (i, d) in detections.iter().enumerate() {
            if d.centroid.iter().any(|v| !v.is_finite()) {
                return Err(GraphError::invalid(format!("detections[{i}].centroid"), "not a finite 3-vector"));
            }
            if d.extent.iter().any(|v| !v.is_finite()) {
                return Err(GraphError::invalid(format!("detections[{i}].extent"), "not finite"));
            }
            if !(0.0..=1.0).contains(&d.confidence) {
                return Err(GraphError::invalid(format!("detections[{i}].confidence"), format!("{} is outside [0, 1]", d.confidence)));
            }
        }
        if scan.floor.iter().chain(&scan.walls).any(|p| !p[0].is_finite() || !p[1].is_finite()) {
            return Err(GraphError::invalid("scan", "contains a non-finite point"));
        }
        let embeddings: Vec<Arc<[f32]>> = detections.iter().map(|d| self.embedder.embed(d.category.name())).collect::<Result<_>>()?;
        let mut report = IntegrateReport::default();
        for (d, f) in detections.iter().zip(embeddings) {
            match self.associate(d) {
                Some(id) => {
                    self.update_object(id, d);
                    self.merge_twins(id);
                    report.updated += 1;
                }
                None => {
                    self.create_object(d, &f, pose);
                    report.created += 1;
                }
            }
        }
        if !scan.floor.is_empty() || !scan.walls.is_empty() {
            self.map_changed |= self.map.integrate(pose.x, pose.z, scan);
            self.rooms_dirty = true;
        }
        if report.created + report.updated > 0 || self.rooms_dirty {
            self.revision += 1;
        }
        report.revision = self.revision;
        Ok(report)
    }

    /// Whether a detection-like `(category, position, extent)` is the same object as node `n`.
    fn same_object(&self, n: &Node, category: Category, position: [f32; 3], extent: [f32; 4], confidence: f32) -> bool {
        let Some(nc) = n.category else { return false };
        // A low-confidence detection right on a node of a category it is often confused
        // with (Chair/ArmChair, Pot/Pan …) is that node mislabelled.
        let confused = confidence < 0.7
            && crate::perception::confusable(nc).contains(&category)
            && dist(n.position, position) <= 0.25;
        (nc == category || confused)
            && (n.position[1] - position[1]).abs() < self.config.association_height
            && (dist(n.position, position) <= self.config.association_radius || overlap(n.extent, extent) >= self.config.association_overlap)
    }

    /// Object nodes of `category` that the given position/extent matches, nearest first.
    fn matches(&self, category: Category, position: [f32; 3], extent: [f32; 4], confidence: f32, except: Option<NodeId>) -> Vec<NodeId> {
        // Search as far as the footprint reaches, so large furniture finds its twin.
        let reach = ((extent[2] - extent[0]).max(extent[3] - extent[1]) + 0.1).max(1.5);
        let mut found: Vec<(f32, NodeId)> = self
            .objects
            .locate_within_distance(xz(position), reach * reach)
            .filter(|p| Some(p.data) != except)
            .map(|p| &self.nodes[&p.data])
            .filter(|n| self.same_object(n, category, position, extent, confidence))
            .map(|n| (dist(n.position, position), n.id))
            .collect();
        // Exact-category matches first, then by distance.
        let exact = |id: NodeId| self.nodes[&id].category != Some(category);
        found.sort_by(|a, b| exact(a.1).cmp(&exact(b.1)).then(a.0.total_cmp(&b.0)).then(a.1.cmp(&b.1)));
        found.into_iter().map(|f| f.1).collect()
    }

    /// The object node a detection re-observes, if any: the same category at a similar
    /// height, and near it or covering its footprint.
    fn associate(&self, d: &ObjectDetection) -> Option<NodeId> {
        self.matches(d.category, d.centroid, d.extent, d.confidence, None).first().copied()
    }

    /// Folds every same-category twin that `id`'s grown footprint now covers into `id`.
    fn merge_twins(&mut self, id: NodeId) {
        let n = &self.nodes[&id];
        let (c, p, e) = (n.category.expect("object"), n.position, n.extent);
        for twin in self.matches(c, p, e, 1.0, Some(id)) {
            let Some(t) = self.nodes.get(&twin).cloned() else { continue };
            self.detach(twin);
            self.objects.remove(&Point::new(xz(t.position), twin));
            self.nodes.remove(&twin);
            let keep = self.nodes.get_mut(&id).expect("survivor");
            let (a, b) = (keep.observations as f32, t.observations as f32);
            let old = keep.position;
            for k in 0..3 {
                keep.position[k] = (keep.position[k] * a + t.position[k] * b) / (a + b);
            }
            keep.extent = [keep.extent[0].min(t.extent[0]), keep.extent[1].min(t.extent[1]), keep.extent[2].max(t.extent[2]), keep.extent[3].max(t.extent[3])];
            keep.observations += t.observations;
            keep.instance = keep.instance.or(t.instance);
            for (c, v) in &t.votes {
                *keep.votes.entry(*c).or_default() += v;
            }
            self.moved(id, old);
        }
    }

    /// After object `id` moved from `old`: re-index it and shift its group's mean.
    fn moved(&mut self, id: NodeId, old: [f32; 3]) {
        let (new, group) = (self.nodes[&id].position, self.nodes[&id].parent);
        self.objects.remove(&Point::new(xz(old), id));
        self.objects.insert(Point::new(xz(new), id));
        if let Some(g) = group {
            let s = self.sums.get_mut(&g).expect("group sums");
            for k in 0..3 {
                s.0[k] += (new[k] - old[k]) as f64;
            }
            self.refresh_group(g);
        }
    }

    fn update_object(&mut self, id: NodeId, d: &ObjectDetection) {
        let old = {
            let n = self.nodes.get_mut(&id).expect("associated node exists");
            let old = n.position;
            // Running mean, capped so a long-observed node still follows new evidence.
            let w = n.observations.min(30) as f32;
            for k in 0..3 {
                n.position[k] = (n.position[k] * w + d.centroid[k]) / (w + 1.0);
            }
            n.extent = [n.extent[0].min(d.extent[0]), n.extent[1].min(d.extent[1]), n.extent[2].max(d.extent[2]), n.extent[3].max(d.extent[3])];
            n.observations += 1;
            *n.votes.entry(d.category).or_default() += 1;
            old
        };
        self.moved(id, old);
        self.revote(id);
    }

    /// Sets an object's category to its majority vote; a changed label changes its
    /// embedding, so it leaves and rejoins its group to keep the group's mean exact.
    fn revote(&mut self, id: NodeId) {
        let n = &self.nodes[&id];
        let Some((&major, _)) = n.votes.iter().max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0))) else { return };
        if n.category == Some(major) {
            return;
        }
        let Ok(f) = self.embedder.embed(major.name()) else { return };
        let group = n.parent;
        if let Some(g) = group {
            self.detach(id);
            let n = self.nodes.get_mut(&id).expect("object");
            n.category = Some(major);
            n.label = major.name().to_string();
            n.embedding = f.to_vec();
            if self.nodes.contains_key(&g) {
                self.attach(id, g);
            } else {
                self.regroup(id);
            }
        } else {
            let n = self.nodes.get_mut(&id).expect("object");
            n.category = Some(major);
            n.label = major.name().to_string();
            n.embedding = f.to_vec();
        }
    }

    fn create_object(&mut self, d: &ObjectDetection, f: &[f32], pose: &Pose) {
        let id = self.new_node(Level::Object, d.centroid, f.to_vec(), d.category.name().to_string());
        {
            let n = self.nodes.get_mut(&id).expect("just inserted");
            n.votes.insert(d.category, 1);
            n.category = Some(d.category);
            n.observations = 1;
            n.extent = d.extent;
            n.seen_from = [pose.x, pose.z];
            n.instance = d.instance;
        }
        self.objects.insert(Point::new(xz(d.centroid), id));
        self.regroup(id);
    }

    /// The merge rule: `id` joins the best-scoring group within the merge distance if it
    /// reaches the threshold, or founds a new group.
    fn regroup(&mut self, id: NodeId) {
        let (p, f) = (self.nodes[&id].position, self.nodes[&id].embedding.clone());
        let md = self.config.merge_distance;
        let mut best: Option<(f32, NodeId)> = None;
        for g in self.groups.locate_within_distance(xz(p), md * md) {
            let s = self.merge_score(p, &f, &self.nodes[&g.data]);
            if s >= self.config.merge_threshold && best.is_none_or(|(b, bid)| s > b || (s == b && g.data < bid)) {
                best = Some((s, g.data));
            }
        }
        match best {
            Some((_, g)) => self.attach(id, g),
            None => {
                let g = self.new_node(Level::Group, p, f.clone(), String::new());
                self.sums.insert(g, ([0.0; 3], vec![0.0; f.len()]));
                self.groups.insert(Point::new(xz(p), g));
                self.attach(id, g);
            }
        }
    }

    /// Makes `child` (an object) a member of group `g`, updating the online averages.
    fn attach(&mut self, child: NodeId, g: NodeId) {
        let (p, f) = {
            let n = self.nodes.get_mut(&child).expect("child");
            n.parent = Some(g);
            (n.position, n.embedding.clone())
        };
        let s = self.sums.get_mut(&g).expect("group sums");
        for k in 0..3 {
            s.0[k] += p[k] as f64;
        }
        for (a, b) in s.1.iter_mut().zip(&f) {
            *a += b;
        }
        self.nodes.get_mut(&g).expect("group").children.push(child);
        self.refresh_group(g);
    }

    fn detach(&mut self, child: NodeId) {
        let Some(g) = self.nodes[&child].parent else { return };
        let (p, f) = (self.nodes[&child].position, self.nodes[&child].embedding.clone());
        let s = self.sums.get_mut(&g).expect("group sums");
        for k in 0..3 {
            s.0[k] -= p[k] as f64;
        }
        for (a, b) in s.1.iter_mut().zip(&f) {
            *a -= b;
        }
        self.nodes.get_mut(&g).expect("group").children.retain(|&c| c != child);
        self.nodes.get_mut(&child).expect("child").parent = None;
        if self.nodes[&g].children.is_empty() {
            let pos = self.nodes[&g].position;
            self.groups.remove(&Point::new(xz(pos), g));
            self.sums.remove(&g);
            if let Some(room) = self.nodes[&g].parent {
                if let Some(r) = self.nodes.get_mut(&room) {
                    r.children.retain(|&c| c != g);
                }
            }
            self.nodes.remove(&g);
        } else {
            self.refresh_group(g);
        }
    }

    /// Recomputes a group's mean position and embedding from its sums, and its label
    /// and staleness.
    fn refresh_group(&mut self, g: NodeId) {
        let (sum_p, sum_f) = self.sums[&g].clone();
        let n = self.nodes[&g].children.len().max(1) as f64;
        let pos = [(sum_p[0] / n) as f32, (sum_p[1] / n) as f32, (sum_p[2] / n) as f32];
        let emb: Vec<f32> = sum_f.iter().map(|v| (*v as f64 / n) as f32).collect();
        let mut cats: Vec<String> = self.nodes[&g].children.iter().map(|c| self.nodes[c].label.clone()).collect();
        cats.sort();
        cats.dedup();
        let old = self.nodes[&g].position;
        if old != pos {
            self.groups.remove(&Point::new(xz(old), g));
            self.groups.insert(Point::new(xz(pos), g));
        }
        let drift = self.config.drift_threshold;
        let node = self.nodes.get_mut(&g).expect("group");
        node.position = pos;
        node.embedding = emb;
        node.label = cats.join(", ");
        node.summary_stale = match &node.summary_ref {
            None => true,
            Some(r) => 1.0 - cosine(r, &node.embedding) > drift,
        };
    }

    /// Records the planner's summary of a group or room; it stays fresh until the node's
    /// embedding drifts.
    pub fn set_summary(&mut self, id: NodeId, summary: &str) -> Result<()> {
        let n = self.nodes.get_mut(&id).ok_or(GraphError::NodeNotFound(id))?;
        if n.level == Level::Object {
            return Err(GraphError::invalid("node", "objects have no summary"));
        }
        n.summary = Some(summary.to_string());
        n.summary_ref = Some(n.embedding.clone());
        n.summary_stale = false;
        Ok(())
    }

    /// Recomputes the room level from the occupancy map if it changed.
    pub fn refresh_rooms(&mut self) {
        if !self.rooms_dirty {
            return;
        }
        self.rooms_dirty = false;
        if std::mem::take(&mut self.map_changed) {
            self.segmentation = Arc::new(self.map.segment(&self.config.rooms));
            self.room_memo.clear();
        }
        let seg = self.segmentation.clone();
        // Each object's room: walk from just in front of it, on the side it was seen from.
        let mut room_of: HashMap<NodeId, u32> = HashMap::new();
        for n in self.nodes.values().filter(|n| n.level == Level::Object) {
            let (dx, dz) = (n.seen_from[0] - n.position[0], n.seen_from[1] - n.position[2]);
            let len = (dx * dx + dz * dz).sqrt().max(1e-6);
            let probe = [n.position[0] + 0.2 * dx / len, n.position[2] + 0.2 * dz / len];
            let room = match self.room_memo.get(&n.id) {
                Some(&(p, r)) if p == probe => r,
                _ => {
                    let r = seg.room_of(probe[0], probe[1], 3.0);
                    self.room_memo.insert(n.id, (probe, r));
                    r
                }
            };
            if let Some(r) = room {
                room_of.insert(n.id, r);
            }
        }
        // Split groups that straddle rooms: minority members found their own group.
        let groups: Vec<NodeId> = self.nodes.values().filter(|n| n.level == Level::Group).map(|n| n.id).collect();
        for g in groups {
            let children = self.nodes[&g].children.clone();
            let mut votes: BTreeMap<u32, usize> = BTreeMap::new();
            for c in &children {
                if let Some(&r) = room_of.get(c) {
                    *votes.entry(r).or_default() += 1;
                }
            }
            let Some((&major, _)) = votes.iter().max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0))) else { continue };
            let mut by_room: BTreeMap<u32, Vec<NodeId>> = BTreeMap::new();
            for c in children {
                if let Some(&r) = room_of.get(&c) {
                    if r != major {
                        by_room.entry(r).or_default().push(c);
                    }
                }
            }
            for (_, members) in by_room {
                let first = members[0];
                let (p, f) = (self.nodes[&first].position, self.nodes[&first].embedding.clone());
                let ng = self.new_node(Level::Group, p, f.clone(), String::new());
                self.sums.insert(ng, ([0.0; 3], vec![0.0; f.len()]));
                self.groups.insert(Point::new(xz(p), ng));
                for m in members {
                    self.detach(m);
                    self.attach(m, ng);
                }
            }
        }
        // Room nodes: keep ids by the overlap of members with the previous rooms.
        let old_rooms: Vec<NodeId> = self.nodes.values().filter(|n| n.level == Level::Room).map(|n| n.id).collect();
        let mut group_room: BTreeMap<NodeId, u32> = BTreeMap::new();
        for n in self.nodes.values().filter(|n| n.level == Level::Group) {
            let mut votes: BTreeMap<u32, usize> = BTreeMap::new();
            for c in &n.children {
                if let Some(&r) = room_of.get(c) {
                    *votes.entry(r).or_default() += 1;
                }
            }
            if let Some((&r, _)) = votes.iter().max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0))) {
                group_room.insert(n.id, r);
            }
        }
        let mut label_to_node: HashMap<u32, NodeId> = HashMap::new();
        let mut used: Vec<NodeId> = Vec::new();
        for l in 0..seg.rooms {
            let members: Vec<NodeId> = group_room.iter().filter(|(_, r)| **r == l).map(|(g, _)| *g).collect();
            let prev = old_rooms
                .iter()
                .filter(|r| !used.contains(r))
                .max_by_key(|r| (members.iter().filter(|g| self.nodes[g].parent == Some(**r)).count(), std::cmp::Reverse(**r)))
                .copied()
                .filter(|r| members.iter().any(|g| self.nodes[g].parent == Some(*r)));
            let id = match prev {
                Some(r) => r,
                None => self.new_node(Level::Room, [0.0; 3], vec![0.0; self.embedder.dim()], String::new()),
            };
            used.push(id);
            label_to_node.insert(l, id);
        }
        for r in old_rooms.iter().filter(|r| !used.contains(r)) {
            self.nodes.remove(r);
        }
        for n in self.nodes.values_mut() {
            if n.level == Level::Room {
                n.children.clear();
            } else if n.level == Level::Group {
                n.parent = None;
            }
        }
        for (g, l) in &group_room {
            let r = label_to_node[l];
            self.nodes.get_mut(g).expect("group").parent = Some(r);
            self.nodes.get_mut(&r).expect("room").children.push(*g);
        }
        // Room position and embedding: means over member objects.
        let drift = self.config.drift_threshold;
        for &r in label_to_node.values() {
            let objs: Vec<NodeId> = self.nodes[&r].children.iter().flat_map(|g| self.nodes[g].children.clone()).collect();
            let dim = self.embedder.dim();
            let (mut p, mut f) = ([0.0f32; 3], vec![0.0f32; dim]);
            for o in &objs {
                let n = &self.nodes[o];
                for k in 0..3 {
                    p[k] += n.position[k];
                }
                for (a, b) in f.iter_mut().zip(&n.embedding) {
                    *a += b;
                }
            }
            let k = objs.len().max(1) as f32;
            let room = self.nodes.get_mut(&r).expect("room");
            room.position = p.map(|v| v / k);
            room.embedding = f.into_iter().map(|v| v / k).collect();
            room.label = format!("room with {} objects", objs.len());
            room.summary_stale = match &room.summary_ref {
                None => true,
                Some(re) => 1.0 - cosine(re, &room.embedding) > drift,
            };
        }
        self.revision += 1;
    }

    /// Confirmed object nodes (see [`GraphConfig::min_observations`]).
    pub fn confirmed_objects(&self) -> usize {
        self.nodes.values().filter(|n| n.level == Level::Object && n.is_confirmed(self.config.min_observations)).count()
    }

    /// The objects under a room (through its groups).
    pub fn room_objects(&self, room: NodeId) -> Vec<NodeId> {
        self.nodes.get(&room).map_or_else(Vec::new, |r| r.children.iter().flat_map(|g| self.nodes[g].children.clone()).collect())
    }

    /// Every edge: Near edges within each level's distance, and ChildOf/ParentOf pairs.
    pub fn edges(&self) -> Vec<Edge> {
        let mut out = Vec::new();
        self.near_edges(Level::Object, &self.objects, &mut out);
        self.near_edges(Level::Group, &self.groups, &mut out);
        // Rooms are few (one per room explored): pairs directly.
        let d2 = self.config.edge_distance[2];
        let rooms: Vec<&Node> = self.nodes.values().filter(|n| n.level == Level::Room).collect();
        for a in &rooms {
            for b in &rooms {
                let d = dist(a.position, b.position);
                if a.id != b.id && d <= d2 {
                    out.push(Edge { from: a.id, to: b.id, relation: Relation::Near, distance: d });
                }
            }
        }
        for n in self.nodes.values() {
            if let Some(p) = n.parent.and_then(|p| self.nodes.get(&p)) {
                let d = dist(n.position, p.position);
                out.push(Edge { from: n.id, to: p.id, relation: Relation::ChildOf, distance: d });
                out.push(Edge { from: p.id, to: n.id, relation: Relation::ParentOf, distance: d });
            }
        }
        out
    }

    /// Near edges among the nodes of `level`, found through that level's R-tree.
    fn near_edges(&self, level: Level, tree: &RTree<Point>, out: &mut Vec<Edge>) {
        let lim = self.config.edge_distance[level as usize];
        for n in self.nodes.values().filter(|n| n.level == level) {
            for p in tree.locate_within_distance(xz(n.position), lim * lim) {
                let m = &self.nodes[&p.data];
                let d = dist(n.position, m.position);
                if m.id != n.id && d <= lim {
                    out.push(Edge { from: n.id, to: m.id, relation: Relation::Near, distance: d });
                }
            }
        }
    }

    /// The ancestors of a node, nearest first.
    pub fn ancestors(&self, id: NodeId) -> Vec<NodeId> {
        let mut out = Vec::new();
        let mut cur = self.nodes.get(&id).and_then(|n| n.parent);
        while let Some(p) = cur {
            out.push(p);
            cur = self.nodes.get(&p).and_then(|n| n.parent);
        }
        out
    }
}
