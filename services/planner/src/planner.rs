//! The planner: cluster summaries D(c) and the unseen-target prior φ(q, c) from a
//! language model (through the cache), Greedy-TSPP and grounding from [`crate::plan`].
//!
//! An LLM answer that fails validation is retried once; a second failure, or a backend
//! that is down, makes the heuristic answer that part, and the plan records why.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;
use std::time::Instant;

use domain::Category;
use scenegraph::{Embedder, Level, Node};
use serde::{Deserialize, Serialize};

use crate::cache::{key, Cached, LlmCache};
use crate::llm::{place_phrases, place_score, sanitize_label, validate_scores, words, LlmError, Phrase, Place, SharedBackend, MAX_MEMBERS};
use crate::plan::{plan_with, Plan, PlanRequest, PlannerConfig, Priors};

/// What one plan cost.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Accounting {
    /// Backend calls made (one per summary or scoring pass; cache hits excluded).
    pub llm_invocations: u32,
    /// Of those, the calls for summaries (the rest scored the unseen-target prior).
    #[serde(default)]
    pub summary_invocations: u32,
    pub cache_hits: u32,
    /// Calls whose reply failed validation (each retried once).
    pub invalid_replies: u32,
    /// Why the heuristic answered some part, if it did (the first reason).
    pub fallback: Option<String>,
    /// Answers (summaries, priors) the language model gave, fresh or cached.
    pub llm_answers: u32,
    pub latency_ms: f64,
}

/// Plans with an optional language model; `None` is the heuristic backend.
pub struct Planner {
    backend: Option<SharedBackend>,
    encoder: Arc<dyn Embedder>,
    cache: Arc<LlmCache>,
    pub config: PlannerConfig,
}

/// Member labels as a prompt shows them: THOR names as words, sanitized, sorted, unique,
/// at most [`MAX_MEMBERS`].
pub fn normalize_members<'a>(labels: impl IntoIterator<Item = &'a str>) -> Vec<String> {
    let mut m: Vec<String> = labels.into_iter().map(|s| sanitize_label(&words(s))).filter(|s| !s.is_empty()).collect();
    m.sort();
    m.dedup();
    m.truncate(MAX_MEMBERS);
    m
}

/// A group's members: its label's category names.
pub fn members(group: &Node) -> Vec<String> {
    normalize_members(group.label.split(", "))
}

/// The heuristic D(c): the first two members, "sink and toaster area".
pub fn heuristic_summary(members: &[String]) -> String {
    match members {
        [] => "empty area".into(),
        [a] => format!("{a} area"),
        [a, b, ..] => format!("{a} and {b} area"),
    }
}

impl Planner {
    pub fn new(backend: Option<SharedBackend>, encoder: Arc<dyn Embedder>, cache: Arc<LlmCache>, config: PlannerConfig) -> Self {
        Planner { backend, encoder, cache, config }
    }

    /// Name of the configured backend.
    pub fn backend_name(&self) -> &str {
        self.backend.as_ref().map_or("heuristic", |b| b.name())
    }

    pub fn encoder(&self) -> &Arc<dyn Embedder> {
        &self.encoder
    }

    pub fn cache(&self) -> &LlmCache {
        &self.cache
    }

    /// Calls the backend with one retry on an invalid reply.
    fn call<T>(&self, acct: &mut Accounting, f: impl Fn() -> Result<T, LlmError>) -> Result<T, LlmError> {
        acct.llm_invocations += 1;
        match f() {
            Err(e @ LlmError::Invalid { .. }) => {
                acct.invalid_replies += 1;
                tracing::debug!(target: "sagenav::planner", "invalid reply, retrying once: {e}");
                acct.llm_invocations += 1;
                f().inspect_err(|e| {
                    if matches!(e, LlmError::Invalid { .. }) {
                        acct.invalid_replies += 1;
                    }
                })
            }
            r => r,
        }
    }

    fn note_fallback(acct: &mut Accounting, what: &str, e: &LlmError) {
        tracing::warn!(target: "sagenav::planner", "{what}: {e}; the heuristic answers");
        if acct.fallback.is_none() {
            acct.fallback = Some(format!("{what}: {e}"));
        }
    }

    /// D(c) for a group: its fresh graph summary if it has one, else the cache, else the backend.
    pub fn summary(&self, group: &Node, acct: &mut Accounting) -> String {
        if let (Some(s), false) = (&group.summary, group.summary_stale) {
            return s.clone();
        }
        self.summarize_members(&members(group), acct)
    }

    /// D(c) for sanitized member labels: the cache, else the backend, else the heuristic.
    pub fn summarize_members(&self, m: &[String], acct: &mut Accounting) -> String {
        let Some(b) = &self.backend else { return heuristic_summary(m) };
        let k = key(&["summary", &b.model_id(), &m.join("\u{1}")]);
        if let Some(Cached::Summary(s)) = self.cache.get(&k) {
            acct.cache_hits += 1;
            acct.llm_answers += 1;
            return s;
        }
        let before = acct.llm_invocations;
        let reply = self.call(acct, || b.summarize(m));
        acct.summary_invocations += acct.llm_invocations - before;
        match reply {
            Ok(s) => {
                acct.llm_answers += 1;
                self.cache.put(k, Cached::Summary(s.clone()));
                s
            }
            Err(e) => {
                Self::note_fallback(acct, "summary", &e);
                heuristic_summary(m)
            }
        }
    }

    /// φ's log-scores for `target` over `places`, or `None` when the heuristic must answer.
    pub fn compatibility(&self, target: Category, places: &[Place], acct: &mut Accounting) -> Option<Vec<f32>> {
        let b = self.backend.as_ref()?;
        let t = words(target.name());
        if b.scores_phrases() {
            return self.compatibility_by_phrase(b, &t, places, acct);
        }
        let content: Vec<String> = places.iter().map(|p| format!("{}|{}|{}", p.id, p.summary, p.members.join(","))).collect();
        let k = key(&["compatibility", &b.model_id(), &t, &content.join("\u{1}")]);
        if let Some(Cached::Scores(s)) = self.cache.get(&k)
            && s.len() == places.len()
        {
            acct.cache_hits += 1;
            acct.llm_answers += 1;
            return Some(s);
        }
        match self.call(acct, || b.compatibility(&t, places)) {
            Ok(s) => {
                acct.llm_answers += 1;
                self.cache.put(k, Cached::Scores(s.clone()));
                Some(s)
            }
            Err(e) => {
                Self::note_fallback(acct, "unseen-target prior", &e);
                None
            }
        }
    }

    /// φ for a backend that scores places by their phrases ([`crate::llm::place_phrases`]):
    /// every phrase is cached under its own content (target, relation, text), and one call
    /// scores only the phrases the cache does not hold. A place whose summary and members
    /// were each scored before — in any place, under any id, beside any other places —
    /// asks nothing, and the scores are exactly those of asking about everything at once.
    fn compatibility_by_phrase(&self, b: &SharedBackend, target: &str, places: &[Place], acct: &mut Accounting) -> Option<Vec<f32>> {
        let model = b.model_id();
        let key_of = |(rel, text): &Phrase| key(&["phrase-compatibility", &model, target, rel.tag(), text]);
        let per_place: Vec<Vec<Phrase>> = places.iter().map(place_phrases).collect();
        let mut known: HashMap<Phrase, f32> = HashMap::new();
        let mut missing: Vec<Phrase> = Vec::new();
        for ph in per_place.iter().flatten() {
            if known.contains_key(ph) || missing.contains(ph) {
                continue;
            }
            match self.cache.get(&key_of(ph)) {
                Some(Cached::Scores(s)) if s.len() == 1 => {
                    known.insert(ph.clone(), s[0]);
                }
                _ => missing.push(ph.clone()),
            }
        }
        if missing.is_empty() {
            acct.cache_hits += 1;
        } else {
            match self.call(acct, || b.phrase_scores(target, &missing).and_then(|s| validate_scores(s, missing.len()))) {
                Ok(fresh) => {
                    for (ph, v) in missing.into_iter().zip(fresh) {
                        self.cache.put(key_of(&ph), Cached::Scores(vec![v]));
                        known.insert(ph, v);
                    }
                }
                Err(e) => {
                    Self::note_fallback(acct, "unseen-target prior", &e);
                    return None;
                }
            }
        }
        acct.llm_answers += 1;
        Some(per_place.iter().map(|ps| place_score(known[&ps[0]], &ps[1..].iter().map(|p| known[p]).collect::<Vec<_>>())).collect())
    }

    /// Plans: summaries for the unvisited groups, φ if the target is unseen, then TSPP.
    pub fn plan(&self, req: &PlanRequest<'_>) -> (Plan, Accounting) {
        self.plan_unless(req, &|| false).expect("never cancelled")
    }

    /// [`Self::plan`], giving up (`None`) as soon as `cancelled()` says so: it is asked
    /// before each summary and before the prior, so a plan nobody waits for any more
    /// stops spending the cores within one LLM call.
    pub fn plan_unless(&self, req: &PlanRequest<'_>, cancelled: &dyn Fn() -> bool) -> Option<(Plan, Accounting)> {
        let t0 = Instant::now();
        let mut acct = Accounting::default();
        let groups: Vec<&Node> = req.subgraph.nodes.iter().map(|n| &n.node).filter(|n| n.level == Level::Group && !req.visited.contains(&n.id)).collect();
        let seen = req.subgraph.nodes.iter().any(|n| n.node.level == Level::Object && n.node.category == Some(req.target));
        let mut summaries = BTreeMap::new();
        let mut summary_embeddings = BTreeMap::new();
        for g in &groups {
            if cancelled() {
                return None;
            }
            let s = self.summary(g, &mut acct);
            match self.encoder.embed(&s) {
                Ok(e) => {
                    summary_embeddings.insert(g.id, e.to_vec());
                }
                Err(e) => tracing::warn!(target: "sagenav::planner", "embedding a summary: {e}"),
            }
            summaries.insert(g.id, s);
        }
        let mut prior = None;
        if cancelled() {
            return None;
        }
        if !seen && !groups.is_empty() {
            let places: Vec<Place> = groups.iter().map(|g| Place { id: g.id, summary: summaries[&g.id].clone(), members: members(g) }).collect();
            if let Some(scores) = self.compatibility(req.target, &places, &mut acct) {
                prior = Some(softmax(places.iter().map(|p| p.id).zip(scores)));
            }
        }
        // The plan is the LLM's if any of its answers shaped it; `fallback` says which parts were not.
        let llm_answered = self.backend.is_some() && acct.llm_answers > 0;
        let mut plan = plan_with(req, &self.config, &Priors { summaries: summaries.clone(), summary_embeddings, prior });
        plan.backend = if llm_answered { self.backend_name().to_string() } else { "heuristic".into() };
        plan.summaries = summaries;
        plan.llm_invocations = acct.llm_invocations;
        acct.latency_ms = t0.elapsed().as_secs_f64() * 1e3;
        Some((plan, acct))
    }
}

/// Normalizes log-scores into a distribution.
pub fn softmax(scores: impl Iterator<Item = (u64, f32)>) -> BTreeMap<u64, f32> {
    let v: Vec<(u64, f32)> = scores.collect();
    let max = v.iter().map(|s| s.1).fold(f32::NEG_INFINITY, f32::max);
    let z: f32 = v.iter().map(|s| (s.1 - max).exp()).sum();
    v.into_iter().map(|(id, s)| (id, (s - max).exp() / z)).collect()
}
