//! The embedded Gemma 3: the cache-aware forward agrees with a single pass (the upstream
//! module's mask bug would break this), and the calibrated prior puts household objects
//! in their rooms — the quality check FACTS.md records.

use std::collections::BTreeSet;
use std::sync::Arc;

use candle::IndexOp;
use domain::Category;
use planner::llm::embedded::{EmbeddedBackend, EmbeddedLm};
use planner::llm::gemma::Gemma;
use planner::llm::{LlmBackend, Phrase, Place};
use planner::{LlmCache, PlanRequest, Planner, PlannerConfig};
use scenegraph::Embedder;

fn place(id: u64, summary: &str) -> Place {
    Place { id, summary: summary.into(), members: vec![] }
}

#[test]
fn a_forward_on_top_of_the_cache_equals_one_pass() {
    let path = models::ensure_split(&models::GEMMA).expect("Gemma GGUF (run `sagenav models fetch`)");
    let (model, content) = Gemma::load(&path, 128).unwrap();
    let tok = planner::llm::tokenizer::from_gguf(&content).unwrap();
    let mut ids = vec![2u32];
    ids.extend(tok.encode("In a house, a toaster is most likely found in the kitchen", false).unwrap().get_ids());
    let split = 5;
    let mut one = model.cache();
    let full = model.log_probs(&model.forward(&ids, &mut one).unwrap()).unwrap();
    let mut two = model.cache();
    model.forward(&ids[..split], &mut two).unwrap();
    let tail = model.log_probs(&model.forward(&ids[split..], &mut two).unwrap()).unwrap();
    assert_eq!(two.len(), ids.len());
    let diff = (full.i(split..).unwrap() - &tail).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(diff < 1e-2, "max log-prob difference {diff}");
    // Scoring a continuation equals summing the single pass's log-probs.
    let mut head = model.cache();
    let h = model.forward(&ids[..split], &mut head).unwrap();
    let first = model.log_probs(&h.i(split - 1..split).unwrap()).unwrap().i(0).unwrap();
    let scored = model.score_continuation(&head, &first, &ids[split..]).unwrap();
    let summed: f32 = (split..ids.len()).map(|p| full.i((p - 1, ids[p] as usize)).unwrap().to_scalar::<f32>().unwrap()).sum();
    assert!((scored - summed).abs() < 5e-2, "{scored} vs {summed}");
}

#[test]
fn the_calibrated_prior_puts_household_objects_in_their_rooms() {
    let b = EmbeddedBackend::load_default().unwrap();
    let places = [place(1, "kitchen"), place(2, "bedroom"), place(3, "bathroom")];
    for (target, want) in [("toaster", 1), ("bed", 2), ("toilet", 3), ("kettle", 1), ("alarm clock", 2)] {
        let s = b.compatibility(target, &places).unwrap();
        let best = places[s.iter().enumerate().max_by(|x, y| x.1.total_cmp(y.1)).unwrap().0].id;
        assert_eq!(best, want, "{target}: {s:?}");
    }
    let s = b.summarize(&["toaster".into(), "sink".into(), "stove burner".into()]).unwrap();
    assert!(s.contains("kitchen"), "{s:?}");
}

#[test]
fn completions_stop_at_the_end_of_the_label() {
    let path = models::ensure_split(&models::GEMMA).unwrap();
    let lm = EmbeddedLm::load(&path).unwrap();
    let p = lm.prompt(planner::llm::prompts::SUMMARY_HEAD, "Objects: bed, pillow, dresser\nPlace:").unwrap();
    let line = lm.complete_line(&p, 8).unwrap();
    assert!(!line.contains('\n') && !line.contains(',') && !line.trim().is_empty(), "{line:?}");
}

#[test]
fn a_second_identical_plan_is_answered_from_the_cache() {
    let enc: Arc<dyn Embedder> = Arc::new(scenegraph::TextEncoder::load_default().unwrap());
    let backend = Arc::new(EmbeddedBackend::load_default().unwrap());
    let planner = Planner::new(Some(backend.clone()), enc.clone(), Arc::new(LlmCache::memory()), PlannerConfig::default());
    let sub = crate::plan::labelled_subgraph(&enc);
    let q = enc.embed("AlarmClock").unwrap();
    let visited = BTreeSet::new();
    let req = PlanRequest { target: Category::AlarmClock, target_embedding: &q, subgraph: &sub, agent: [0.0; 3], visited: &visited };
    let (plan, acct) = planner.plan(&req);
    assert_eq!(plan.backend, "embedded", "{:?}", acct.fallback);
    assert_eq!(acct.llm_invocations, 3, "two summaries and one prior");
    assert_eq!(plan.summaries.len(), 2);
    assert!(plan.waypoints.iter().any(|w| w.is_virtual));
    let (again, acct2) = planner.plan(&req);
    assert_eq!((acct2.llm_invocations, acct2.cache_hits), (0, 3));
    assert_eq!(again.waypoints, plan.waypoints);
    // With the cache disabled the same plan asks the model again, and again.
    let uncached = Planner::new(Some(backend), enc.clone(), Arc::new(LlmCache::disabled()), PlannerConfig::default());
    for _ in 0..2 {
        let (p, a) = uncached.plan(&req);
        assert_eq!((a.llm_invocations, a.cache_hits), (3, 0));
        assert_eq!(p.waypoints, plan.waypoints, "the same answers, uncached");
    }
    // φ's argmax is the bedroom cluster, not the kitchen one.
    let best = plan.prior.iter().max_by(|a, b| a.1.total_cmp(b.1)).map(|(&id, _)| id);
    assert_eq!(best, Some(20), "{:?} {:?}", plan.summaries, plan.prior);
}

/// The embedded model, recording the phrases each prior call is asked about.
struct Recording {
    inner: Arc<EmbeddedBackend>,
    asked: std::sync::Mutex<Vec<Vec<String>>>,
}

impl LlmBackend for Recording {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn model_id(&self) -> String {
        self.inner.model_id()
    }
    fn summarize(&self, members: &[String]) -> Result<String, planner::llm::LlmError> {
        self.inner.summarize(members)
    }
    fn compatibility(&self, target: &str, places: &[Place]) -> Result<Vec<f32>, planner::llm::LlmError> {
        self.inner.compatibility(target, places)
    }
    fn scores_phrases(&self) -> bool {
        self.inner.scores_phrases()
    }
    fn phrase_scores(&self, target: &str, phrases: &[Phrase]) -> Result<Vec<f32>, planner::llm::LlmError> {
        self.asked.lock().unwrap().push(phrases.iter().map(|(_, t)| t.clone()).collect());
        self.inner.phrase_scores(target, phrases)
    }
}

fn with_members(id: u64, summary: &str, members: &[&str]) -> Place {
    Place { id, summary: summary.into(), members: members.iter().map(|m| m.to_string()).collect() }
}

/// φ is cached phrase by phrase: a plan asks the model only about the summaries and
/// members it has not scored before, whatever the places they come in, and the scores
/// are exactly those of asking about every place at once.
#[test]
fn the_prior_asks_only_about_phrases_it_has_not_scored() {
    let enc: Arc<dyn Embedder> = Arc::new(scenegraph::TextEncoder::load_default().unwrap());
    let inner = Arc::new(EmbeddedBackend::load_default().unwrap());
    let rec = Arc::new(Recording { inner: inner.clone(), asked: Default::default() });
    let planner = Planner::new(Some(rec.clone()), enc, Arc::new(LlmCache::memory()), PlannerConfig::default());
    let first = [with_members(1, "bedroom", &["bed", "pillow"]), with_members(2, "kitchen", &["toaster"])];
    let mut acct = planner::Accounting::default();
    let s1 = planner.compatibility(Category::AlarmClock, &first, &mut acct).unwrap();
    assert_eq!((acct.llm_invocations, acct.cache_hits), (1, 0));
    assert_eq!(rec.asked.lock().unwrap()[0], ["bedroom", "bed", "pillow", "kitchen", "toaster"]);
    // The same places under other ids, and a new one whose only new phrase is its
    // summary: one call, about that summary.
    let second = [with_members(7, "kitchen", &["toaster"]), with_members(8, "bathroom", &["bed"]), with_members(9, "bedroom", &["bed", "pillow"])];
    let mut acct = planner::Accounting::default();
    let s2 = planner.compatibility(Category::AlarmClock, &second, &mut acct).unwrap();
    assert_eq!(acct.llm_invocations, 1);
    assert_eq!(rec.asked.lock().unwrap().last().unwrap(), &vec!["bathroom".to_string()]);
    assert_eq!((s2[0], s2[2]), (s1[1], s1[0]));
    assert_eq!(s2, inner.compatibility("alarm clock", &second).unwrap(), "as if asked about all at once");
    // A member set never seen together, of phrases all scored: no call at all, and the
    // score of asking.
    let mixed = [with_members(10, "kitchen", &["pillow", "toaster"])];
    let mut acct = planner::Accounting::default();
    let s3 = planner.compatibility(Category::AlarmClock, &mixed, &mut acct).unwrap();
    assert_eq!((acct.llm_invocations, acct.cache_hits), (0, 1));
    assert_eq!(s3, inner.compatibility("alarm clock", &mixed).unwrap());
    assert_eq!(rec.asked.lock().unwrap().len(), 2);
    // The same place for another target is another question.
    let mut acct = planner::Accounting::default();
    planner.compatibility(Category::Pan, &first[..1], &mut acct).unwrap();
    assert_eq!(acct.llm_invocations, 1);
    // With the cache disabled every phrase is asked again, with the same scores.
    let uncached = Planner::new(Some(rec.clone()), Arc::new(scenegraph::TextEncoder::load_default().unwrap()), Arc::new(LlmCache::disabled()), PlannerConfig::default());
    let mut acct = planner::Accounting::default();
    assert_eq!(uncached.compatibility(Category::AlarmClock, &second, &mut acct).unwrap(), s2);
    assert_eq!(acct.llm_invocations, 1);
    assert_eq!(rec.asked.lock().unwrap().last().unwrap().len(), 6, "every distinct phrase of the three places");
}
