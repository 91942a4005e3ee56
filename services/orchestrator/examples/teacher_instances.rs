//! Does the waypoint teacher head for the target the agent saw? Once the target is in
//! the agent's graph, the teacher gives the shortest-path expert's action, which leads
//! to the nearest success state of *any* instance of the category. Where the scene
//! holds several, that may be one the agent has never seen, and the label then cannot
//! be read from the agent's inputs.
//!
//! For each episode this runs the teacher (as `teacher_spl` does) and, at every step
//! after the target is in the graph and the navigator heads for it, compares the
//! teacher's action with the shortest path's action to the instance nearest the
//! navigator's waypoint (the seen target's estimated position). It also counts the
//! teacher's steps by where their label comes from.
//!
//! `cargo run --release -p sagenav-orchestrator --example teacher_instances -- robothor val 500`

mod common;

use domain::Action;
use orchestrator::train::{EpisodeEnv, Teacher};
use sim::oracle::DistanceField;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let parts = common::Parts::from_args(&args);
    let (benchmark, split, eps, h) = (parts.benchmark, parts.split, &parts.episodes, parts.harness());
    let (mut multi, mut compared, mut differ, mut episodes_differ, mut other_instance, mut steps) = (0usize, 0u64, 0u64, 0usize, 0u64, 0u64);
    // The teacher's steps by where its label comes from: no waypoint yet (a left turn), toward a waypoint, the target in the graph.
    let (mut no_waypoint, mut toward_waypoint, mut after_sighting) = (0u64, 0u64, 0u64);
    for ep in eps {
        let mut env = EpisodeEnv::new(h, ep).expect("episode").with_default_navigation().with_teacher(Teacher::Waypoint);
        let scene = env.scene().clone();
        let world = &scene.world;
        let vis = scene.visibility();
        let instances: Vec<(u32, [f32; 3])> = world.spec.objects.iter().filter(|o| o.category == ep.target).map(|o| (o.id, o.centroid())).collect();
        if instances.len() > 1 {
            multi += 1;
        }
        let fields: Vec<DistanceField> = instances.iter().map(|&(id, _)| DistanceField::to_states(world, |s| vis.visible(s).contains(&id))).collect();
        let mut this_differ = 0u64;
        while !env.done {
            let s = env.observe().expect("observe");
            match (s.target_seen, env.waypoint()) {
                (true, _) => after_sighting += 1,
                (false, None) => no_waypoint += 1,
                (false, Some(_)) => toward_waypoint += 1,
            }
            if s.target_seen && instances.len() > 1 {
                if let Some(w) = env.waypoint() {
                    let seen = (0..instances.len())
                        .min_by(|&a, &b| {
                            let d = |k: usize| (instances[k].1[0] - w[0]).hypot(instances[k].1[2] - w[2]);
                            d(a).total_cmp(&d(b))
                        })
                        .expect("instances");
                    let st = env.state();
                    let toward_seen = fields[seen].expert(world, st).unwrap_or(Action::Done);
                    let nearest = (0..instances.len()).min_by_key(|&k| fields[k].distance(st).unwrap_or(u32::MAX)).expect("instances");
                    compared += 1;
                    if nearest != seen {
                        other_instance += 1;
                    }
                    if toward_seen != s.expert {
                        differ += 1;
                        this_differ += 1;
                    }
                }
            }
            env.step(s.expert);
        }
        steps += u64::from(env.t);
        if this_differ > 0 {
            episodes_differ += 1;
        }
        println!("{} target={:?} instances={} differing_steps={} success={}", ep.id, ep.target, instances.len(), this_differ, env.success);
    }
    println!(
        "{benchmark:?} {split:?} {} ({} teacher steps): {} episodes with more than one instance of the target; in them, {} steps after the sighting \
         with a waypoint, {} ({:.1} %) nearer another instance, {} ({:.1} %) labelled otherwise than toward the seen one, in {} episodes",
        eps.len(),
        steps,
        multi,
        compared,
        other_instance,
        100.0 * other_instance as f64 / compared.max(1) as f64,
        differ,
        100.0 * differ as f64 / compared.max(1) as f64,
        episodes_differ
    );
    println!(
        "teacher steps: {no_waypoint} ({:.1} %) with no waypoint and the target unseen, {toward_waypoint} ({:.1} %) toward a waypoint, {after_sighting} ({:.1} %) with the target in the graph",
        100.0 * no_waypoint as f64 / steps.max(1) as f64,
        100.0 * toward_waypoint as f64 / steps.max(1) as f64,
        100.0 * after_sighting as f64 / steps.max(1) as f64
    );
}
