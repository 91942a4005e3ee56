//! How closely a checkpoint follows the waypoint teacher on its own trajectories: the
//! policy drives as training's validation does (`--dagger-rules --val-escape 3`: the
//! navigation rules and evaluation's escape), the teacher labels every state it visits,
//! and the two are counted against each other, before and after the target is in the
//! agent's graph: the action taken (through the rules, the stop gate and the escape) and
//! the network's own greedy action before them. As in training's rollouts, a premature Done is counted, then replaced
//! by the teacher's action so the episode goes on.
//!
//! `cargo run --release -p sagenav-orchestrator --example imitation_gap -- robothor val 100 [CHECKPOINT] [ESCAPE]`
//! (`CHECKPOINT`: `models/policy/robothor-full` by default; `ESCAPE`: evaluation's escape
//! after this many visits to a pose, 3 by default, 0 for none: the escape's drawn actions
//! are counted as the policy's).

mod common;

use domain::Action;
use orchestrator::train::{run_episode_as, EpisodeRecord, Rollout, Teacher};
use rand::SeedableRng;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let parts = common::Parts::from_args(&args);
    let dir = std::path::PathBuf::from(args.get(3).map_or("models/policy/robothor-full", String::as_str));
    let ck = policy::checkpoint::load(&dir, &candle::Device::Cpu).expect("checkpoint");
    let h = parts.harness();
    let after: u32 = args.get(4).map_or(Ok(orchestrator::DEFAULT_ESCAPE_AFTER), |s| s.parse()).expect("escape: a visit count");
    let rollout = if after == 0 { Rollout::Evaluation } else { Rollout::Escaping { after, seed: orchestrator::DEFAULT_SEED } };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(orchestrator::DEFAULT_SEED);
    // Steps by phase (0: target not yet seen, 1: seen), teacher's action, policy's choice;
    // taken, then the network's greedy action.
    let mut counts = [[[0u64; 6]; 6]; 2];
    let mut greedy = [[[0u64; 6]; 6]; 2];
    // Before the sighting, with a waypoint: the teacher's turns by the waypoint's side
    // (0: left, 1: right, from the sine of its bearing in the position code), and the
    // network's greedy action.
    let mut sided = [[[0u64; 6]; 6]; 2];
    // Per phase: steps, and those where the network's greedy action is as short as the
    // teacher's (`EpisodeEnv::equally_short`).
    let mut short = [[0u64; 2]; 2];
    let mut successes = 0;
    for ep in &parts.episodes {
        let mut rec = EpisodeRecord { goal: std::sync::Arc::from(Vec::new()), steps: Vec::new() };
        let out = run_episode_as(h, &ck.policy, ep, Teacher::Waypoint, 0.0, rollout, &mut rng, Some(&mut rec)).expect("episode");
        successes += usize::from(out.success);
        for s in &rec.steps {
            counts[usize::from(s.target_seen)][s.expert][s.chosen] += 1;
            greedy[usize::from(s.target_seen)][s.expert][s.greedy] += 1;
            short[usize::from(s.target_seen)][0] += 1;
            short[usize::from(s.target_seen)][1] += u64::from(s.equally_short[s.greedy]);
            let sin_bearing = s.waypoint.x[s.waypoint.x.len() - 2];
            if !s.target_seen && sin_bearing != 0.0 {
                sided[usize::from(sin_bearing > 0.0)][s.expert][s.greedy] += 1;
            }
        }
    }
    println!("{} on {:?} {} {} (escape after {after}): {successes} successes (premature Done replaced, as in training)", dir.display(), parts.benchmark, parts.split, parts.episodes.len());
    for (phase, [n, k]) in ["before the target is seen", "after"].iter().zip(short) {
        println!("{phase}: the network's greedy action is as short as the teacher's on {k} of {n} steps ({:.1} %)", 100.0 * k as f64 / n.max(1) as f64);
    }
    let name = |a: usize| format!("{:?}", Action::ALL[a]);
    let phases = [
        ("before the target is seen, taken", &counts[0]),
        ("after, taken", &counts[1]),
        ("before the target is seen, the network's greedy action", &greedy[0]),
        ("after, the network's greedy action", &greedy[1]),
        ("before the target is seen, waypoint on the left, the network's greedy action", &sided[0]),
        ("before the target is seen, waypoint on the right, the network's greedy action", &sided[1]),
    ];
    for (phase, m) in phases {
        let total: u64 = m.iter().flatten().sum();
        let agree: u64 = (0..6).map(|a| m[a][a]).sum();
        println!("{phase}: {total} steps, the teacher's action on {agree} ({:.1} %)", 100.0 * agree as f64 / total.max(1) as f64);
        for (a, row) in m.iter().enumerate() {
            let n: u64 = row.iter().sum();
            if n == 0 {
                continue;
            }
            let chosen: Vec<String> = (0..6).filter(|&b| row[b] > 0).map(|b| format!("{} {:.1} %", name(b), 100.0 * row[b] as f64 / n as f64)).collect();
            println!("  teacher {} ({n}): {}", name(a), chosen.join(", "));
        }
    }
}
