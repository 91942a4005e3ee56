//! The waypoint teacher as an agent: what the policy imitates, measured as evaluation
//! measures an agent (success, step SPL), with the navigator's exploration and
//! evaluation's navigation (give-up, retry). The teacher paths over the true map but
//! learns where the target is only when the agent's graph holds it, so its SPL bounds
//! what imitation of it can reach under the same waypoints.
//!
//! `cargo run --release -p sagenav-orchestrator --example teacher_spl -- robothor val 100 [FRONTIERS] [TEACHER]`
//! (`FRONTIERS`: the navigator's frontier rules, `2` by default or `1`; `TEACHER`:
//! `waypoint` by default, or `map` for the same teacher over the agent's own map). Set
//! `TRACE` to an episode id to print its steps on stderr.

mod common;

use orchestrator::train::{EpisodeEnv, Teacher};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let parts = common::Parts::from_args(&args);
    let (benchmark, split, eps, h) = (parts.benchmark, parts.split, &parts.episodes, parts.harness());
    let frontiers: orchestrator::navigator::Frontiers = args.get(3).map_or("2", String::as_str).parse().expect("frontiers: 1 or 2");
    let teacher: Teacher = args.get(4).map_or("waypoint", String::as_str).parse().expect("teacher");
    let (mut succ, mut spl, mut steps_s, mut before_s, mut opt_s, mut turns_s) = (0usize, 0f64, 0u64, 0u64, 0u64, 0u64);
    let trace = std::env::var("TRACE").ok();
    // Steps heading for a waypoint, and those where the true map's label and the agent's differ.
    let (mut toward, mut differ) = (0u64, 0u64);
    for ep in eps {
        let mut env = EpisodeEnv::new(h, ep).expect("episode").with_default_navigation().with_frontiers(frontiers).with_teacher(teacher);
        let (mut first_seen, mut turns) = (None, 0u64);
        while !env.done {
            let s = env.observe().expect("observe");
            if s.target_seen && first_seen.is_none() {
                first_seen = Some(env.t);
            }
            if let Some((true_map, own_map)) = env.waypoint_labels() {
                toward += 1;
                differ += u64::from(true_map != own_map);
            }
            if matches!(s.expert, domain::Action::RotateLeft | domain::Action::RotateRight) {
                turns += 1;
            }
            if trace.as_deref() == Some(ep.id.as_str()) {
                let p = env.pose();
                eprintln!("t={} pose=({:.2},{:.2},{}) waypoint={:?} seen={} action={:?}", env.t, p.x, p.z, p.yaw, env.waypoint(), s.target_seen, s.expert);
            }
            env.step(s.expert);
        }
        let l = ep.optimal_actions + 1;
        if env.success {
            succ += 1;
            spl += f64::from(l) / f64::from(l.max(env.t));
            steps_s += u64::from(env.t);
            before_s += u64::from(first_seen.unwrap_or(env.t));
            opt_s += u64::from(l);
            turns_s += turns;
        }
        println!("{} success={} steps={} optimal={} first_seen={:?} turns={}", ep.id, env.success, env.t, l, first_seen, turns);
    }
    let k = succ.max(1) as f64;
    println!(
        "{teacher:?} teacher on {benchmark:?} {split:?} {} (frontiers {}): SR {:.1} step SPL {:.2}; successes: {:.1} actions ({:.1} turns, {:.1} before the first sighting) for an optimal {:.1}",
        eps.len(),
        frontiers.tag(),
        100.0 * succ as f64 / eps.len() as f64,
        100.0 * spl / eps.len() as f64,
        steps_s as f64 / k,
        turns_s as f64 / k,
        before_s as f64 / k,
        opt_s as f64 / k
    );
    println!("heading for a waypoint: {toward} steps; the labels over the true map and over the agent's own differ on {differ} ({:.1} %)", 100.0 * differ as f64 / toward.max(1) as f64);
}
