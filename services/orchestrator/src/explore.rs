//! Systematic exploration: observe from every cell of a coarse lattice over the reachable
//! floor, in all eight headings at pitch 0 and 30, and integrate each observation into a
//! scene graph. Used to evaluate the graph and to pre-build training graphs offline.

use std::collections::BTreeSet;

use domain::{ObserveOptions, ServiceError};
use scenegraph::{Perceiver, SceneGraph};
use sim::oracle::largest_component;
use sim::{Scene, SimulatorService, State};

/// What an exploration saw.
#[derive(Debug, Clone, Default)]
pub struct Exploration {
    pub observations: usize,
    /// Every object instance with at least one pixel in some observation.
    pub seen: BTreeSet<u32>,
    /// Integration time of each observation, microseconds.
    pub integrate_us: Vec<f64>,
}

/// The lattice poses: every `stride`-th cell (in both axes) of the largest component.
pub fn lattice(scene: &Scene, stride: i32) -> Vec<State> {
    let grid = &scene.world.grid;
    let mut out = Vec::new();
    for c in largest_component(&scene.world) {
        let (i, j) = grid.cells[c as usize];
        if i.rem_euclid(stride) == 0 && j.rem_euclid(stride) == 0 {
            for yaw in 0..8 {
                for pitch in [1, 2] {
                    out.push(State { cell: c, yaw, pitch });
                }
            }
        }
    }
    out
}

/// Explores `scene` and integrates everything into `graph`.
pub fn explore(sim: &SimulatorService, scene: &Scene, perceiver: &mut Perceiver, graph: &mut SceneGraph, stride: i32) -> Result<Exploration, ServiceError> {
    let mut ex = Exploration::default();
    let options = ObserveOptions { resolution: 64, frame: false };
    for state in lattice(scene, stride) {
        let (features, _) = sim.observe_state(scene, state, options)?;
        let pose = scene.world.grid.pose(state);
        ex.seen.extend(features.detections.iter().map(|d| d.instance));
        let t = std::time::Instant::now();
        let dets = perceiver.detect(&features, &pose);
        graph.integrate(&pose, &dets, &features.scan)?;
        ex.integrate_us.push(t.elapsed().as_secs_f64() * 1e6);
        ex.observations += 1;
    }
    Ok(ex)
}
