//! What the teacher examples share: their arguments `BENCHMARK SPLIT N`, and the parts
//! a training episode runs on (the simulator, MiniLM, the heuristic planner) over the
//! split's stratified subset of N episodes.

use std::sync::Arc;

use domain::{Benchmark, Episode, Split};
use orchestrator::train::Harness;
use planner::{LlmCache, Planner, PlannerConfig};
use scenegraph::Embedder;

pub struct Parts {
    pub benchmark: Benchmark,
    pub split: Split,
    pub episodes: Vec<Episode>,
    sim: sim::SimulatorService,
    encoder: Arc<dyn Embedder>,
    planner: Planner,
}

impl Parts {
    /// Parses `BENCHMARK SPLIT N` from `args` (defaults `robothor val 100`) and loads the parts.
    pub fn from_args(args: &[String]) -> Parts {
        let benchmark: Benchmark = args.first().map_or("robothor", String::as_str).parse().expect("benchmark: ithor or robothor");
        let split: Split = args.get(1).map_or("val", String::as_str).parse().expect("split: val or test");
        let n: usize = args.get(2).map_or(Ok(100), |s| s.parse()).expect("episodes: a count");
        let encoder: Arc<dyn Embedder> = Arc::new(scenegraph::TextEncoder::load_default().expect("MiniLM: run `sagenav models fetch`"));
        let planner = Planner::new(None, encoder.clone(), Arc::new(LlmCache::memory()), PlannerConfig::default());
        let sim = sim::SimulatorService::default();
        let all = orchestrator::load_episodes(sim.scenes_store(), benchmark, split, orchestrator::DEFAULT_SEED).expect("episodes");
        let episodes = orchestrator::stratified_subset(&all, n.min(all.len()));
        Parts { benchmark, split, episodes, sim, encoder, planner }
    }

    /// The harness, exploring on RoboTHOR as its checkpoints were trained to.
    pub fn harness(&self) -> Harness<'_> {
        Harness { sim: &self.sim, encoder: &self.encoder, planner: &self.planner, without: Default::default(), explore: self.benchmark == Benchmark::Robothor }
    }
}
