//! Greedy-TSPP follows W exactly; the exact optimum (Held–Karp) matches brute force, and
//! greedy never beats it.

use planner::{exact, greedy, path_weight, weight, Candidate, TsppConfig};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn cand(id: u64, x: f32, z: f32, relevance: f32, f: Vec<f32>) -> Candidate {
    Candidate { id, position: [x, 0.0, z], relevance, levels: [f, vec![], vec![]] }
}

#[test]
fn w_is_semantic_desirability_minus_distance() {
    let cfg = TsppConfig::default();
    let a = cand(1, 0.0, 0.0, 0.5, vec![1.0, 0.0]);
    let b = cand(2, 3.0, 4.0, 0.8, vec![0.6, 0.8]);
    // From the agent at the origin: 1.0·0.8 − 0.1·5 = 0.3.
    assert!((weight(&cfg, None, [0.0; 3], &b) - 0.3).abs() < 1e-6);
    // From a: 1.0·(0.8 + 0.2·cos(a, b) = 0.2·0.6) − 0.1·5 = 0.42.
    assert!((weight(&cfg, Some(&a), a.position, &b) - 0.42).abs() < 1e-6);
}

#[test]
fn greedy_takes_the_best_next_step_each_time() {
    let cfg = TsppConfig::default();
    // Near and mildly relevant vs far and very relevant: from the origin,
    // W(near) = 0.4 − 0.1 = 0.3, W(far) = 0.9 − 0.8 = 0.1, so greedy goes near first.
    let near = cand(1, 1.0, 0.0, 0.4, vec![]);
    let far = cand(2, 8.0, 0.0, 0.9, vec![]);
    assert_eq!(greedy(&cfg, [0.0; 3], &[far.clone(), near.clone()]), vec![1, 0]);
}

fn brute_force(cfg: &TsppConfig, start: [f32; 3], c: &[Candidate]) -> f32 {
    fn perms(items: &mut Vec<usize>, k: usize, out: &mut Vec<Vec<usize>>) {
        if k == items.len() {
            out.push(items.clone());
            return;
        }
        for i in k..items.len() {
            items.swap(k, i);
            perms(items, k + 1, out);
            items.swap(k, i);
        }
    }
    let mut all = Vec::new();
    perms(&mut (0..c.len()).collect(), 0, &mut all);
    all.iter().map(|o| path_weight(cfg, start, c, o)).fold(f32::NEG_INFINITY, f32::max)
}

pub fn random_instance(rng: &mut ChaCha8Rng, n: usize) -> Vec<Candidate> {
    (0..n)
        .map(|i| {
            let f: Vec<f32> = (0..4).map(|_| rng.random_range(-1.0..1.0)).collect();
            cand(i as u64 + 1, rng.random_range(0.0..8.0), rng.random_range(0.0..8.0), rng.random_range(0.0..1.0), f)
        })
        .collect()
}

#[test]
fn the_exact_optimum_matches_brute_force_and_bounds_greedy() {
    let cfg = TsppConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for n in 1..=7 {
        for _ in 0..20 {
            let c = random_instance(&mut rng, n);
            let opt = path_weight(&cfg, [4.0, 0.0, 4.0], &c, &exact(&cfg, [4.0, 0.0, 4.0], &c));
            let bf = brute_force(&cfg, [4.0, 0.0, 4.0], &c);
            assert!((opt - bf).abs() < 1e-4, "n={n}: DP {opt} vs brute force {bf}");
            let g = path_weight(&cfg, [4.0, 0.0, 4.0], &c, &greedy(&cfg, [4.0, 0.0, 4.0], &c));
            assert!(g <= opt + 1e-4, "greedy {g} beat the optimum {opt}");
        }
    }
}

/// The stated bound (README *Results*): on random instances of up to 8 candidates,
/// greedy's path is on average within 1.0 W unit of the optimum — about 10 m of travel
/// at λ_dist = 0.1 — and never more than 2.5 units behind.
#[test]
fn greedy_stays_within_the_stated_gap_of_the_optimum() {
    let cfg = TsppConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for n in [3, 5, 8] {
        let gaps: Vec<f32> = (0..200)
            .map(|_| {
                let c = random_instance(&mut rng, n);
                let start = [4.0, 0.0, 4.0];
                path_weight(&cfg, start, &c, &exact(&cfg, start, &c)) - path_weight(&cfg, start, &c, &greedy(&cfg, start, &c))
            })
            .collect();
        let mean = gaps.iter().sum::<f32>() / gaps.len() as f32;
        let worst = gaps.iter().copied().fold(0.0, f32::max);
        assert!(mean <= 1.0 && worst <= 2.5, "n={n}: mean gap {mean}, worst {worst}");
        assert!(gaps.iter().all(|g| *g >= -1e-4), "greedy beat the optimum");
    }
}
