//! Policy network tests: shapes for every Table IV variant, GAFN's gate bounds and
//! attention, HSGE's sensitivity to the graph, gradients reaching the encoder,
//! egocentric positions, and a checkpoint round trip with `vb.pp` names.

use candle::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use domain::Pose;
use policy::gafn::{Gafn, GafnConfig};
use policy::hsge::{adjacency, Hsge};
use policy::{egocentric, fresh, GraphInput, GraphNode, LastAction, Memory, PolicyConfig, WaypointInput, Without, ACTIONS, CELLS};
use scenegraph::{Level, Relation};

mod grpc;

pub(crate) fn small() -> PolicyConfig {
    PolicyConfig { embed_dim: 16, hidden: 24, e_w_dim: 12, fusion_width: 20, fused_dim: 10, lstm_dim: 18, dropout: 0.0, ..PolicyConfig::default() }
}

pub(crate) fn pattern(n: usize, seed: f32) -> Vec<f32> {
    (0..n).map(|i| ((i as f32 * 0.37 + seed) * 1.7).sin()).collect()
}

pub(crate) fn graph(c: &PolicyConfig, seed: f32) -> GraphInput {
    let levels = [Level::Object, Level::Object, Level::Object, Level::Group, Level::Group, Level::Room];
    let nodes = levels.iter().enumerate().map(|(i, &level)| GraphNode { level, x: pattern(c.node_dim(), seed + i as f32) }).collect();
    let edges = vec![
        (0, 1, Relation::Near),
        (1, 0, Relation::Near),
        (0, 3, Relation::ChildOf),
        (3, 0, Relation::ParentOf),
        (1, 3, Relation::ChildOf),
        (2, 4, Relation::ChildOf),
        (3, 5, Relation::ChildOf),
        (4, 5, Relation::ChildOf),
    ];
    GraphInput { nodes, edges, objects: Vec::new() }
}

#[test]
fn every_table_iv_variant_steps_to_six_finite_logits_and_a_value() {
    let dev = Device::Cpu;
    for without in ["", "hgp", "hsge", "gafn", "hgp,hsge,gafn", "hsge,gafn", "hgp,gafn", "unseen"] {
        let mut c = small();
        c.without = Without::parse(without).unwrap();
        let (p, _) = fresh(c.clone(), &dev, 0).unwrap();
        let wp = if c.without.hgp { WaypointInput::target_only(&pattern(c.embed_dim, 9.0)) } else { WaypointInput { x: pattern(c.node_dim(), 9.0) } };
        let s0 = p.initial_state().unwrap();
        let out = p.step((&pattern(CELLS * c.visual_dim(), 1.0), &graph(&c, 0.0), &wp, Memory::default()), &s0, false).unwrap();
        assert_eq!(out.logits.dims(), &[1, ACTIONS], "{without}");
        assert_eq!(out.value.dims(), &[1, 1]);
        let l: Vec<f32> = out.logits.flatten_all().unwrap().to_vec1().unwrap();
        assert!(l.iter().all(|v| v.is_finite()), "{without}: {l:?}");
        // The recurrent state carries the episode: the same input a step later differs.
        let again = p.step((&pattern(CELLS * c.visual_dim(), 1.0), &graph(&c, 0.0), &wp, Memory::default()), &out.state, false).unwrap();
        let l2: Vec<f32> = again.logits.flatten_all().unwrap().to_vec1().unwrap();
        assert_ne!(l, l2, "{without}: the LSTM state had no effect");
    }
    assert_eq!(Without::parse("hgp,hsge,gafn").unwrap().tag(), "no-hgp-hsge-gafn");
    assert!(Without::parse("hgp,lstm").unwrap_err().contains("\"lstm\""));
    assert!(!Without::parse("unseen").unwrap().own_checkpoint());
    assert!(Without::parse("hgp,unseen").unwrap().own_checkpoint(), "w/o H-GP is trained without waypoints");
    let root = std::path::Path::new("/m");
    assert_eq!(policy::checkpoint::dir_in(root, "ithor", Without::parse("hgp,unseen").unwrap(), false), root.join("ithor-no-hgp"));
    assert_eq!(policy::checkpoint::dir_in(root, "ithor", Without::parse("unseen").unwrap(), true), root.join("ithor-zeroshot-full"));
}

#[test]
fn a_seed_fixes_the_initial_weights() {
    let c = small();
    let logits = |seed: u64| -> Vec<f32> {
        let (p, _) = fresh(c.clone(), &Device::Cpu, seed).unwrap();
        let wp = WaypointInput { x: pattern(c.node_dim(), 1.0) };
        let v = pattern(p.blank_visual().len(), 0.2);
        p.step((&v, &graph(&c, 0.0), &wp, Memory::default()), &p.initial_state().unwrap(), false).unwrap().logits.flatten_all().unwrap().to_vec1().unwrap()
    };
    let vars = |seed: u64| -> Vec<(String, Vec<f32>)> {
        let (_, vm) = fresh(c.clone(), &Device::Cpu, seed).unwrap();
        let mut v: Vec<(String, Vec<f32>)> = vm.data().lock().unwrap().iter().map(|(k, t)| (k.clone(), t.flatten_all().unwrap().to_vec1().unwrap())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    for ((name, a), (_, b)) in vars(3).iter().zip(vars(3).iter()) {
        assert_eq!(a, b, "variable {name} differs between two networks of seed 3");
    }
    assert_eq!(logits(3), logits(3), "the same seed, the same network");
    assert_ne!(logits(3), logits(4), "another seed, another network");
}

#[test]
fn wrong_input_widths_are_errors_naming_what_was_wrong() {
    let c = small();
    let (p, _) = fresh(c.clone(), &Device::Cpu, 0).unwrap();
    let s = p.initial_state().unwrap();
    let wp = WaypointInput { x: pattern(c.node_dim(), 0.0) };
    let e = p.step((&[0.0; 7], &graph(&c, 0.0), &wp, Memory::default()), &s, false).err().unwrap().to_string();
    assert!(e.contains("visual"), "{e}");
    let e = p.step((&p.blank_visual(), &graph(&c, 0.0), &WaypointInput { x: vec![0.0; 3] }, Memory::default()), &s, false).err().unwrap().to_string();
    assert!(e.contains("waypoint"), "{e}");
}

#[test]
fn the_gate_stays_inside_its_alignment_bound_and_attention_chooses_among_keys() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    // Fixed weights: the spread asserted below must not be the luck of the draw.
    let vb = policy::seeded(&vm, 7, &dev);
    let cfg = GafnConfig { visual_dim: 19, cells: CELLS, token_dim: 24, e_w_dim: 12, width: 20, out: 10, eta: 0.5, kappa: 2.0 };
    let g = Gafn::new(&cfg, vb).unwrap();
    let visual = Tensor::from_vec(pattern(CELLS * 19, 0.3), (1, CELLS, 19), &dev).unwrap();
    let tokens = Tensor::from_vec(pattern(4 * 24, 2.0), (1, 4, 24), &dev).unwrap();
    let e_w = Tensor::from_vec(pattern(12, 5.0), (1, 12), &dev).unwrap();
    let o = g.forward(&visual, &tokens, &e_w).unwrap();
    assert_eq!(o.fused.dims(), &[1, 10]);
    let gate: Vec<Vec<f32>> = o.gate.squeeze(0).unwrap().to_vec2().unwrap();
    let align: Vec<Vec<f32>> = o.alignment.squeeze(0).unwrap().to_vec2().unwrap();
    for (row, a) in gate.iter().zip(&align) {
        let bound = 1.0 - 0.5 / (1.0 + (-2.0 * a[0]).exp());
        assert!(a[0].abs() <= 1.0 + 1e-5, "α is a cosine");
        assert!(row.iter().all(|&l| l > 0.0 && l <= bound + 1e-6), "λ outside (0, {bound}]");
    }
    let att: Vec<Vec<f32>> = o.attention.squeeze(0).unwrap().to_vec2().unwrap();
    assert!(att.iter().all(|r| r.len() == 4 && (r.iter().sum::<f32>() - 1.0).abs() < 1e-5));
    assert!(att.iter().any(|r| (r[0] - att[0][0]).abs() > 1e-4), "every cell attends alike: attention is not choosing");
    assert!(att.iter().all(|r| r.iter().filter(|&&w| w > 0.05).count() >= 2), "attention collapsed onto one key");
}

#[test]
fn hsge_sees_the_graph_and_the_waypoint() {
    let dev = Device::Cpu;
    let c = small();
    let vm = VarMap::new();
    let h = Hsge::new(c.node_dim(), c.hidden, 3, c.e_w_dim, 0.0, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let wp = WaypointInput { x: pattern(c.node_dim(), 7.0) };
    let base: Vec<f32> = h.forward(&graph(&c, 0.0), &wp, &dev, false).unwrap().e_w.flatten_all().unwrap().to_vec1().unwrap();
    let other_graph: Vec<f32> = h.forward(&graph(&c, 0.5), &wp, &dev, false).unwrap().e_w.flatten_all().unwrap().to_vec1().unwrap();
    let other_wp: Vec<f32> = h.forward(&graph(&c, 0.0), &WaypointInput { x: pattern(c.node_dim(), 8.0) }, &dev, false).unwrap().e_w.flatten_all().unwrap().to_vec1().unwrap();
    let mut no_edges = graph(&c, 0.0);
    no_edges.edges.clear();
    let isolated: Vec<f32> = h.forward(&no_edges, &wp, &dev, false).unwrap().e_w.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(base.len(), c.e_w_dim);
    assert_ne!(base, other_graph);
    assert_ne!(base, other_wp);
    assert_ne!(base, isolated, "edges carry messages");
    let out = h.forward(&GraphInput::default(), &wp, &dev, false).unwrap();
    assert_eq!(out.tokens.dims(), &[1, 4, c.hidden], "an empty graph still gives four tokens");
    let a: Vec<Vec<f32>> = adjacency(&graph(&c, 0.0), &dev).unwrap().to_vec2().unwrap();
    assert_eq!((a.len(), a[0].len()), (6, 3 * 6), "(node, relation × node)");
    for row in &a {
        for rel in row.chunks(6) {
            let s: f32 = rel.iter().sum();
            assert!(s == 0.0 || (s - 1.0).abs() < 1e-6, "rows are averages");
        }
    }
}

/// HSGE as the paper writes it, one level and one node set at a time, with the
/// waypoint attention explicit: `lin` reads the variables by their `vb.pp` names.
fn hsge_by_the_formulas(vm: &VarMap, g: &GraphInput, w: &WaypointInput, hidden: usize) -> (Vec<f32>, Vec<Vec<f32>>) {
    let dev = Device::Cpu;
    let data = vm.data().lock().unwrap();
    let get = |name: String| data[&name].as_tensor().clone();
    let lin = |x: &Tensor, p: &str, bias: bool| -> Tensor {
        let y = x.matmul(&get(format!("{p}.weight")).t().unwrap()).unwrap();
        if bias { y.broadcast_add(&get(format!("{p}.bias"))).unwrap() } else { y }
    };
    let n = g.nodes.len();
    let x_w = lin(&Tensor::new(w.x.as_slice(), &dev).unwrap().unsqueeze(0).unwrap(), "waypoint", true);
    let x = Tensor::new(g.nodes.iter().map(|v| v.x.clone()).collect::<Vec<_>>(), &dev).ok();
    // A_r[i][j] = 1/deg_r(i) for each edge j → i of relation r (self edges dropped).
    let rel_of = |r: Relation| [Relation::Near, Relation::ChildOf, Relation::ParentOf].iter().position(|&q| q == r).unwrap();
    let mut a = vec![vec![vec![0f32; n]; n]; 3];
    for &(from, to, r) in g.edges.iter().filter(|e| e.0 != e.1) {
        a[rel_of(r)][to][from] = 1.0;
    }
    for row in a.iter_mut().flatten() {
        let d: f32 = row.iter().sum();
        row.iter_mut().for_each(|v| *v /= d.max(1.0));
    }
    let mut pools = Vec::new();
    for (l, level) in Level::ALL.iter().enumerate() {
        let p = format!("level{l}");
        let idx: Vec<u32> = (0..n as u32).filter(|&i| g.nodes[i as usize].level == *level).collect();
        let Some(x) = x.as_ref().filter(|_| !idx.is_empty()) else {
            pools.push(Tensor::zeros((1, hidden), DType::F32, &dev).unwrap());
            continue;
        };
        let mut h = lin(x, &format!("{p}.input"), true);
        for d in 0..3 {
            let q = format!("{p}.layer{d}");
            let mut m = lin(&h, &format!("{q}.self"), true);
            for (r, a_r) in a.iter().enumerate() {
                m = (m + Tensor::new(a_r.clone(), &dev).unwrap().matmul(&lin(&h, &format!("{q}.rel{r}"), false)).unwrap()).unwrap();
            }
            let mean = m.mean_keepdim(1).unwrap();
            let c = m.broadcast_sub(&mean).unwrap();
            let var = c.sqr().unwrap().mean_keepdim(1).unwrap();
            let normed = c.broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap()).unwrap().broadcast_mul(&get(format!("{q}.norm.weight"))).unwrap().broadcast_add(&get(format!("{q}.norm.bias"))).unwrap();
            h = normed.relu().unwrap();
        }
        let h = (h + lin(x, &format!("{p}.residual"), false)).unwrap();
        let h = h.index_select(&Tensor::new(idx.as_slice(), &dev).unwrap(), 0).unwrap();
        let alpha = candle_nn::ops::softmax(&(h.matmul(&x_w.t().unwrap()).unwrap() / (hidden as f64).sqrt()).unwrap(), 0).unwrap();
        pools.push(h.broadcast_add(&alpha.broadcast_mul(&x_w).unwrap()).unwrap().mean_keepdim(0).unwrap());
    }
    let e_w = lin(&lin(&Tensor::cat(&pools, 1).unwrap(), "mlp1", true).relu().unwrap(), "mlp2", true);
    pools.push(x_w);
    (e_w.flatten_all().unwrap().to_vec1().unwrap(), pools.iter().map(|t| t.flatten_all().unwrap().to_vec1().unwrap()).collect())
}

#[test]
fn the_batched_encoder_computes_the_papers_formulas_for_every_graph_of_a_batch() {
    let dev = Device::Cpu;
    let c = small();
    let vm = VarMap::new();
    let mut h = Hsge::new(c.node_dim(), c.hidden, 3, c.e_w_dim, 0.0, policy::seeded(&vm, 3, &dev)).unwrap();
    // Graphs of different sizes (padding), one with a level missing, one empty.
    let mut no_room = graph(&c, 1.0);
    no_room.nodes.truncate(5);
    no_room.edges.retain(|e| e.0 < 5 && e.1 < 5);
    let mut bigger = graph(&c, 2.0);
    bigger.nodes.extend(graph(&c, 3.0).nodes);
    bigger.edges.extend(graph(&c, 0.0).edges.iter().map(|&(a, b, r)| (a + 6, b + 6, r)));
    bigger.edges.push((7, 7, Relation::Near));
    let graphs = [graph(&c, 0.0), no_room, GraphInput::default(), bigger];
    let wps: Vec<WaypointInput> = (0..4).map(|i| WaypointInput { x: pattern(c.node_dim(), 7.0 + i as f32) }).collect();
    let close = |a: &[f32], b: &[f32], what: &str| {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 2e-5, "{what}: {x} vs {y}");
        }
    };
    for frozen in [false, true] {
        if frozen {
            h.freeze().unwrap();
        }
        let out = h.forward_batch(&graphs.iter().collect::<Vec<_>>(), &wps.iter().collect::<Vec<_>>(), &dev, false).unwrap();
        assert_eq!(out.tokens.dims(), &[4, 4, c.hidden]);
        for (s, (g, w)) in graphs.iter().zip(&wps).enumerate() {
            let (e_w, tokens) = hsge_by_the_formulas(&vm, g, w, c.hidden);
            close(&out.e_w.get(s).unwrap().to_vec1::<f32>().unwrap(), &e_w, "E_w");
            for (k, t) in tokens.iter().enumerate() {
                close(&out.tokens.get(s).unwrap().get(k).unwrap().to_vec1::<f32>().unwrap(), t, "token");
            }
        }
    }
}

#[test]
fn gradients_reach_the_graph_encoder_and_the_fusion() {
    let dev = Device::Cpu;
    let c = small();
    let (p, vm) = fresh(c.clone(), &dev, 0).unwrap();
    let s = p.initial_state().unwrap();
    let out = p.step((&pattern(CELLS * c.visual_dim(), 1.0), &graph(&c, 0.0), &WaypointInput { x: pattern(c.node_dim(), 3.0) }, Memory::default()), &s, true).unwrap();
    let loss = (out.logits.sum_all().unwrap() + out.value.sum_all().unwrap()).unwrap();
    let grads = loss.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let mut missing: Vec<&String> = data.iter().filter(|(_, v)| grads.get(v.as_tensor()).is_none()).map(|(k, _)| k).collect();
    missing.sort();
    assert!(missing.is_empty(), "variables without a gradient: {missing:?}");
    for name in ["hsge.level0.layer2.rel0.weight", "hsge.level1.residual.weight", "hsge.mlp2.weight", "gafn.gate1.weight", "gafn.k.weight", "lstm0.weight_ih_l0", "pi.weight"] {
        let var = data.get(name).unwrap_or_else(|| panic!("no variable {name}; have {:?}", data.keys().take(8).collect::<Vec<_>>()));
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(norm > 0.0, "{name} gets no gradient");
    }
}

#[test]
fn positions_are_egocentric() {
    let ahead = egocentric(&Pose { x: 1.0, z: 1.0, yaw: 0, pitch: 0 }, [1.0, 0.5, 3.0]);
    assert!((ahead[0]).abs() < 1e-5 && (ahead[2] - 2.0).abs() < 1e-5 && ahead[1] == 0.5);
    // Facing +x (yaw 90), a point at +x is ahead and a point at +z is to the left.
    let p = Pose { x: 0.0, z: 0.0, yaw: 90, pitch: 0 };
    let a = egocentric(&p, [2.0, 0.0, 0.0]);
    let l = egocentric(&p, [0.0, 0.0, 2.0]);
    assert!((a[2] - 2.0).abs() < 1e-5 && a[0].abs() < 1e-5);
    assert!((l[0] + 2.0).abs() < 1e-5, "{l:?}");
}

#[test]
fn a_checkpoint_round_trips_with_vb_pp_names() {
    let dev = Device::Cpu;
    let c = small();
    let (p, vm) = fresh(c.clone(), &dev, 0).unwrap();
    let dir = std::env::temp_dir().join(format!("sagenav-policy-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("policy.safetensors");
    vm.save(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let vb = VarBuilder::from_buffered_safetensors(bytes, DType::F32, &dev).unwrap();
    let q = policy::Policy::new(c.clone(), vb).unwrap();
    let (g, wp, v) = (graph(&c, 0.0), WaypointInput { x: pattern(c.node_dim(), 3.0) }, pattern(CELLS * c.visual_dim(), 1.0));
    let a: Vec<f32> = p.step((&v, &g, &wp, Memory::default()), &p.initial_state().unwrap(), false).unwrap().logits.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = q.step((&v, &g, &wp, Memory::default()), &q.initial_state().unwrap(), false).unwrap().logits.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(a, b);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_clip_encoder_turns_a_frame_into_a_seven_by_seven_patch_grid() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let clip = policy::clip::ClipEncoder::new(VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let (w, h) = (64, 48);
    let frame = |phase: usize| -> Vec<u8> { (0..w * h * 3).map(|i| ((i * 7 + phase * 31) % 256) as u8).collect() };
    let a = clip.encode(&frame(0), w, h).unwrap();
    assert_eq!(a.dims(), &[CELLS, 512]);
    let b = clip.encode(&frame(1), w, h).unwrap();
    let va: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
    let vb2: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
    assert!(va.iter().all(|v| v.is_finite()));
    assert_ne!(va, vb2, "different frames, different features");
    assert!(clip.encode(&[0u8; 10], w, h).is_err());
    // The real architecture: ViT-B/32's parameter count, about 88 M.
    let params: usize = vm.all_vars().iter().map(|v| v.elem_count()).sum();
    assert!((87_000_000..89_000_000).contains(&params), "{params} parameters");
}

#[test]
fn rgcn_messages_on_a_four_node_graph_match_the_hand_computation() {
    use policy::hsge::RgcnLayer;
    let dev = Device::Cpu;
    let t = |v: &[f32], shape: (usize, usize)| Tensor::from_slice(v, shape, &dev).unwrap();
    // W_self = I (bias 0), W_near = 2I, W_child_of = [[0,1],[1,0]], W_parent_of = 0.
    let weights = std::collections::HashMap::from([
        ("self.weight".to_string(), t(&[1., 0., 0., 1.], (2, 2))),
        ("self.bias".to_string(), Tensor::zeros(2, DType::F32, &dev).unwrap()),
        ("rel0.weight".to_string(), t(&[2., 0., 0., 2.], (2, 2))),
        ("rel1.weight".to_string(), t(&[0., 1., 1., 0.], (2, 2))),
        ("rel2.weight".to_string(), t(&[0., 0., 0., 0.], (2, 2))),
        ("norm.weight".to_string(), Tensor::ones(2, DType::F32, &dev).unwrap()),
        ("norm.bias".to_string(), Tensor::zeros(2, DType::F32, &dev).unwrap()),
    ]);
    let layer = RgcnLayer::new(2, VarBuilder::from_tensors(weights, DType::F32, &dev)).unwrap();
    let node = |level| GraphNode { level, x: vec![0.0; 2] };
    // Edges deliver `from`'s state to `to`. A self edge is ignored (the self loop has its own weight).
    let g = GraphInput {
        nodes: vec![node(Level::Object), node(Level::Object), node(Level::Object), node(Level::Group)],
        edges: vec![(0, 1, Relation::Near), (2, 1, Relation::Near), (1, 3, Relation::ChildOf), (3, 0, Relation::ParentOf), (2, 2, Relation::Near)],
        objects: Vec::new(),
    };
    let h = t(&[1., 0., 0., 1., 1., 1., 2., 0.], (4, 2));
    let m: Vec<Vec<f32>> = layer.messages(&h, &adjacency(&g, &dev).unwrap()).unwrap().to_vec2().unwrap();
    // node 0: itself, and a ParentOf message with zero weight → (1, 0)
    // node 1: itself (0, 1) + 2 · mean((1, 0), (1, 1)) = (0, 1) + (2, 1) → (2, 2)
    // node 2: itself → (1, 1)
    // node 3: itself (2, 0) + swap(h1) = (2, 0) + (1, 0) → (3, 0)
    assert_eq!(m, vec![vec![1., 0.], vec![2., 2.], vec![1., 1.], vec![3., 0.]]);
}

#[test]
fn the_alignment_penalty_falls_as_alignment_rises_and_the_gate_falls_with_it() {
    use policy::gafn::damping;
    let dev = Device::Cpu;
    let alphas = [-1.0f32, -0.5, 0.0, 0.5, 1.0];
    let a = Tensor::from_slice(&alphas, (5, 1), &dev).unwrap();
    let d: Vec<f32> = damping(&a, 0.5, 2.0).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert!((d[2] - 0.75).abs() < 1e-6, "1 − 0.5·σ(0) = 0.75, got {}", d[2]);
    assert!((d[4] - (1.0 - 0.5 / (1.0 + (-2.0f32).exp()))).abs() < 1e-6);
    assert!(d.windows(2).all(|w| w[1] < w[0]), "penalty must fall as α rises: {d:?}");
    // With the MLP's weight on α_t zeroed, λ differs between cells only by the penalty.
    let vm = VarMap::new();
    let cfg = GafnConfig { visual_dim: 6, cells: 5, token_dim: 4, e_w_dim: 3, width: 8, out: 2, eta: 0.5, kappa: 2.0 };
    let g = Gafn::new(&cfg, policy::seeded(&vm, 7, &dev)).unwrap();
    {
        let data = vm.data().lock().unwrap();
        let w = &data["gate1.weight"];
        let mut rows: Vec<Vec<f32>> = w.as_tensor().to_vec2().unwrap();
        rows.iter_mut().for_each(|r| r[3 * 8] = 0.0);
        w.set(&Tensor::new(rows, &dev).unwrap()).unwrap();
    }
    let row = Tensor::from_vec(pattern(8, 0.4), (1, 8), &dev).unwrap();
    let same = |r: &Tensor| r.broadcast_as((5, 8)).unwrap().contiguous().unwrap();
    let (f_v, f_a, e) = (same(&row), same(&Tensor::from_vec(pattern(8, 1.1), (1, 8), &dev).unwrap()), Tensor::from_vec(pattern(8, 2.3), (1, 8), &dev).unwrap());
    let lambda: Vec<Vec<f32>> = g.gate(&f_v, &f_a, &e, &a).unwrap().to_vec2().unwrap();
    for k in 0..8 {
        for c in 1..5 {
            assert!(lambda[c][k] < lambda[c - 1][k], "λ must fall as α rises (unit {k})");
            assert!((lambda[c][k] / lambda[0][k] - d[c] / d[0]).abs() < 1e-5, "λ's ratio is the penalty's");
        }
    }
}

#[test]
fn a_batched_step_equals_the_steps_one_by_one() {
    let dev = Device::Cpu;
    let c = small();
    let (p, _vm) = fresh(c.clone(), &dev, 0).unwrap();
    let mut inputs: Vec<(Vec<f32>, GraphInput, WaypointInput)> =
        (0..3).map(|i| (pattern(CELLS * c.visual_dim(), i as f32), graph(&c, i as f32 * 0.5), WaypointInput { x: pattern(c.node_dim(), 3.0 + i as f32) })).collect();
    // Graphs of different sizes are padded in the batch: one smaller, one empty.
    inputs[1].1.nodes.truncate(4);
    inputs[1].1.edges.retain(|e| e.0 < 4 && e.1 < 4);
    inputs[2].1 = GraphInput::default();
    // Distinct, non-zero states: each sample has taken one step already.
    let states: Vec<_> = inputs.iter().map(|(v, g, w)| p.step((v, g, w, Memory::default()), &p.initial_state().unwrap(), false).unwrap().state).collect();
    // Each sample took another last action: the batch keeps them apart.
    let last = [LastAction { action: Some(2), no_effect: true }, LastAction { action: Some(0), no_effect: false }, LastAction::default()];
    let one: Vec<_> = inputs.iter().zip(&states).zip(last).map(|(((v, g, w), s), l)| p.step((v, g, w, Memory { last: l, ..Memory::default() }), s, false).unwrap()).collect();
    let refs: Vec<_> = inputs.iter().zip(last).map(|((v, g, w), l)| (v.as_slice(), g, w, Memory { last: l, ..Memory::default() })).collect();
    let flat = |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
    // As one batch on one thread, and in parts on two (parts of 2 and 1 samples).
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let batch = pool.install(|| p.step_batch(&refs, &states.iter().collect::<Vec<_>>())).unwrap();
        assert_eq!(batch.len(), 3);
        for (a, b) in one.iter().zip(&batch) {
            for (x, y) in flat(&a.logits).iter().zip(flat(&b.logits)).chain(flat(&a.state.layers[1].c).iter().zip(flat(&b.state.layers[1].c))) {
                assert!((x - y).abs() < 1e-5, "{threads} threads: {x} vs {y}");
            }
        }
    }
    assert!(p.step_batch(&refs, &states.iter().take(2).collect::<Vec<_>>()).is_err(), "3 inputs, 2 states");
}

#[test]
fn a_saved_checkpoint_loads_with_its_config_and_digest_and_a_mismatch_names_the_checkpoint() {
    use sha2::Digest;
    let dev = Device::Cpu;
    let c = small();
    let (p, vm) = fresh(c.clone(), &dev, 0).unwrap();
    let dir = std::env::temp_dir().join(format!("sagenav-ckpt-{}", std::process::id()));
    policy::checkpoint::save(&dir, &c, &vm, serde_json::json!({"command": "test"})).unwrap();
    let ck = policy::checkpoint::load(&dir, &dev).unwrap();
    assert_eq!(ck.policy.config, c);
    assert_eq!(ck.training["command"], "test");
    let bytes = std::fs::read(dir.join("policy.safetensors")).unwrap();
    assert_eq!(ck.sha256, sha2::Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect::<String>());
    let (v, g, w) = (pattern(CELLS * c.visual_dim(), 1.0), graph(&c, 0.0), WaypointInput { x: pattern(c.node_dim(), 3.0) });
    let a = p.step((&v, &g, &w, Memory::default()), &p.initial_state().unwrap(), false).unwrap().logits.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = ck.policy.step((&v, &g, &w, Memory::default()), &ck.policy.initial_state().unwrap(), false).unwrap().logits.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    // Weights are stored as f16: each comes back as exactly its f16 rounding, all of them named.
    let (orig, back) = (vm.data().lock().unwrap(), ck.vars.data().lock().unwrap());
    assert_eq!(orig.len(), back.len());
    for (name, var) in orig.iter() {
        let want: Vec<f32> = var.as_tensor().to_dtype(DType::F16).unwrap().to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let got: Vec<f32> = back[name].as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(want, got, "{name}");
    }
    assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-2 * x.abs().max(1.0)), "{a:?} vs {b:?}");
    // Training from it (`--init`): a fresh f32 network takes the same weights.
    let (_, init) = fresh(c.clone(), &dev, 7).unwrap();
    policy::checkpoint::load_weights_into(&dir, &init, &dev).unwrap();
    for (name, var) in init.data().lock().unwrap().iter() {
        assert_eq!(var.as_tensor().dtype(), DType::F32, "{name}");
        assert_eq!(var.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap(), back[name].as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap(), "{name}");
    }
    // A config that describes another network: the error names the checkpoint.
    let other = PolicyConfig { without: Without { gafn: true, ..Without::default() }, ..c };
    std::fs::write(dir.join("config.json"), serde_json::to_string(&serde_json::json!({"policy": other})).unwrap()).unwrap();
    let e = policy::checkpoint::load(&dir, &dev).err().expect("mismatch").to_string();
    assert!(e.contains(&dir.display().to_string()) && e.contains("do not fit"), "{e}");
    std::fs::write(dir.join("config.json"), "{not json").unwrap();
    assert!(policy::checkpoint::load(&dir, &dev).err().unwrap().to_string().contains("config.json"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_loaded_checkpoint_runs_on_f16_weights_and_computes_what_its_f32_network_does() {
    let dev = Device::Cpu;
    for without in [Without::default(), Without { hsge: true, gafn: true, ..Without::default() }] {
        let c = PolicyConfig { last_action: true, ego_map: true, without, ..small() };
        let (p, vm) = fresh(c.clone(), &dev, 3).unwrap();
        assert_eq!(p.f16_products().0, 0, "a network being trained keeps f32 weights");
        let dir = std::env::temp_dir().join(format!("sagenav-ckpt-f16-{}-{}", std::process::id(), without.tag()));
        policy::checkpoint::save(&dir, &c, &vm, serde_json::json!({})).unwrap();
        let ck = policy::checkpoint::load(&dir, &dev).unwrap();
        let (half, all) = ck.policy.f16_products();
        assert!(all >= 6 && half == all, "{half} of {all} products on f16 weights");
        // The same weights (f16 values in f32) through candle's f32 products.
        let mut f32_net = policy::Policy::new(c.clone(), VarBuilder::from_varmap(&ck.vars, DType::F32, &dev)).unwrap();
        f32_net.freeze().unwrap();
        assert_eq!(f32_net.f16_products().0, 0);
        let inputs: Vec<_> = (0..3).map(|i| (pattern(CELLS * c.visual_dim(), i as f32), graph(&c, i as f32 * 2.0), WaypointInput { x: pattern(c.node_dim(), 3.0 + i as f32) })).collect();
        let refs: Vec<_> = inputs.iter().map(|(v, g, w)| (&v[..], g, w, Memory::default())).collect();
        let (s0, s1) = (ck.policy.initial_state().unwrap(), f32_net.initial_state().unwrap());
        let a = ck.policy.step_batch(&refs, &[&s0, &s0, &s0]).unwrap();
        let b = f32_net.step_batch(&refs, &[&s1, &s1, &s1]).unwrap();
        for (x, y) in a.iter().zip(&b) {
            for (t, u) in [(&x.logits, &y.logits), (&x.value, &y.value), (&x.state.layers[1].h, &y.state.layers[1].h)] {
                let (t, u) = (t.flatten_all().unwrap().to_vec1::<f32>().unwrap(), u.flatten_all().unwrap().to_vec1::<f32>().unwrap());
                assert!(t.iter().zip(&u).all(|(t, u)| (t - u).abs() <= 1e-5 * u.abs().max(1.0)), "{} network: {t:?} vs {u:?}", without.tag());
                assert_ne!(t, vec![0.0; t.len()]);
            }
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

#[test]
fn a_network_that_reads_the_last_action_starts_from_one_that_did_not_and_computes_the_same() {
    let dev = Device::Cpu;
    let old = PolicyConfig { last_action: false, ..small() };
    let new = PolicyConfig { last_action: true, ..old.clone() };
    assert_eq!(new.lstm_input_dim(), old.lstm_input_dim() + policy::LAST_ACTION_DIM);
    let (_, vm) = fresh(old.clone(), &dev, 5).unwrap();
    let dir = std::env::temp_dir().join(format!("sagenav-widen-{}", std::process::id()));
    policy::checkpoint::save(&dir, &old, &vm, serde_json::json!({})).unwrap();
    let before = policy::checkpoint::load(&dir, &dev).unwrap().policy;
    // Fresh weights for the wider network, then the old ones over them.
    let (after, init) = fresh(new.clone(), &dev, 9).unwrap();
    policy::checkpoint::load_weights_into(&dir, &init, &dev).unwrap();
    let w = init.data().lock().unwrap()[policy::checkpoint::WIDENED_ON_INIT].as_tensor().clone();
    let extra = w.narrow(1, old.lstm_input_dim(), policy::LAST_ACTION_DIM).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
    assert_eq!(extra, 0.0, "the last action's columns start at zero");
    let (v, g, wp) = (pattern(CELLS * old.visual_dim(), 1.0), graph(&old, 0.0), WaypointInput { x: pattern(old.node_dim(), 3.0) });
    let logits = |p: &policy::Policy, l: LastAction| -> Vec<f32> {
        let s = p.step((&v, &g, &wp, Memory::default()), &p.initial_state().unwrap(), false).unwrap().state;
        p.step((&v, &g, &wp, Memory { last: l, ..Memory::default() }), &s, false).unwrap().logits.flatten_all().unwrap().to_vec1().unwrap()
    };
    let blocked = LastAction { action: Some(0), no_effect: true };
    let a = logits(&before, blocked);
    let b = logits(&after, blocked);
    assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5), "{a:?} vs {b:?}");
    // A freshly initialized network of the new shape does read it.
    let (fresh_new, _) = fresh(new, &dev, 9).unwrap();
    assert_ne!(logits(&fresh_new, blocked), logits(&fresh_new, LastAction { action: Some(0), no_effect: false }));
    assert_eq!(LastAction::default().features(), [0.0; policy::LAST_ACTION_DIM]);
    assert_eq!(blocked.features(), [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    // Anything else of another shape is still refused, naming the tensor.
    let (_, other) = fresh(PolicyConfig { lstm_dim: old.lstm_dim + 2, ..old }, &dev, 1).unwrap();
    let e = policy::checkpoint::load_weights_into(&dir, &other, &dev).err().expect("another LSTM width").to_string();
    assert!(e.contains("shape mismatch"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_network_that_reads_the_ego_map_starts_from_one_that_did_not_and_computes_the_same() {
    use policy::{EgoMap, EGO_CELLS, EGO_MAP_CODE};
    let dev = Device::Cpu;
    let old = PolicyConfig { last_action: true, ..small() };
    let new = PolicyConfig { ego_map: true, ..old.clone() };
    assert_eq!(new.lstm_input_dim(), old.lstm_input_dim() + EGO_MAP_CODE);
    let (_, vm) = fresh(old.clone(), &dev, 5).unwrap();
    let dir = std::env::temp_dir().join(format!("sagenav-egomap-{}", std::process::id()));
    policy::checkpoint::save(&dir, &old, &vm, serde_json::json!({})).unwrap();
    let before = policy::checkpoint::load(&dir, &dev).unwrap().policy;
    let (after, init) = fresh(new.clone(), &dev, 9).unwrap();
    policy::checkpoint::load_weights_into(&dir, &init, &dev).unwrap();
    // A map with something in every channel somewhere.
    let mut map = EgoMap::default();
    for (i, b) in map.0.iter_mut().enumerate() {
        *b = (i % 8) as u8 | (((i % 32) as u8) << 3);
    }
    let memory = Memory { last: LastAction { action: Some(0), no_effect: true }, map };
    let (v, g, wp) = (pattern(CELLS * old.visual_dim(), 1.0), graph(&old, 0.0), WaypointInput { x: pattern(old.node_dim(), 3.0) });
    let logits = |p: &policy::Policy, m: Memory| -> Vec<f32> { p.step((&v, &g, &wp, m), &p.initial_state().unwrap(), false).unwrap().logits.flatten_all().unwrap().to_vec1().unwrap() };
    let (a, b) = (logits(&before, memory), logits(&after, memory));
    assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5), "the new inputs start unread: {a:?} vs {b:?}");
    // A fresh network of the new shape reads the map: another map, other logits.
    let (fresh_new, _) = fresh(new, &dev, 9).unwrap();
    assert_ne!(logits(&fresh_new, memory), logits(&fresh_new, Memory { map: EgoMap::default(), ..memory }));
    // Each cell decodes to free, wall, blocked and visits / 31.
    let f = map.features();
    assert_eq!(f.len(), EGO_CELLS * 4);
    assert_eq!(&f[7 * 4..8 * 4], &[1.0, 1.0, 1.0, 7.0 / 31.0]);
    assert_eq!(&f[31 * 4..32 * 4], &[1.0, 1.0, 1.0, 1.0]);
    assert_eq!(&f[0..4], &[0.0; 4]);
    // Without --init's allowance, a checkpoint lacking the encoder is refused, naming it.
    std::fs::write(dir.join("config.json"), serde_json::to_string(&serde_json::json!({"policy": PolicyConfig { ego_map: true, ..old.clone() }})).unwrap()).unwrap();
    let e = policy::checkpoint::load(&dir, &dev).err().expect("a checkpoint without the map encoder").to_string();
    assert!(e.contains("ego_map"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Two-dimensional embeddings chosen by hand: Microwave the target, Toaster at cosine 0.5.
struct Table;

impl scenegraph::Embedder for Table {
    fn embed(&self, text: &str) -> scenegraph::Result<std::sync::Arc<[f32]>> {
        Ok(match text {
            "Microwave" => vec![1.0, 0.0],
            "Toaster" => vec![0.5, 0.75f32.sqrt()],
            _ => vec![0.0, 1.0],
        }
        .into())
    }
    fn dim(&self) -> usize {
        2
    }
}

#[test]
fn reach_marks_the_cells_where_the_target_is_seen_within_the_success_distance() {
    use domain::{Category, Detection};
    let det = |category, bbox, z: f32| Detection { instance: 1, category, pixels: 10, bbox, centroid: [0.0, 1.0, z], depth_mean: z, extent: [0.0; 4] };
    let pose = Pose { x: 0.0, z: 0.0, yaw: 0, pitch: 0 };
    let goal = [1.0, 0.0];
    // At 64 px a cell is 64/7 px: columns 10..30 → cells 1..=3, rows 20..25 → row 2.
    let near = det(Category::Microwave, [10, 20, 30, 25], 1.0);
    let far = det(Category::Microwave, [40, 50, 60, 60], 2.0);
    let related = det(Category::Toaster, [0, 60, 5, 63], 1.4);
    let policy::TargetReach { cells: r, sightings } = policy::target_reach(&[near, far, related], 64, &pose, &Table, &goal).unwrap();
    // The stop gate's evidence: the two within reach, with their distances.
    assert_eq!(sightings.len(), 2);
    assert!((sightings[0].relevance - 1.0).abs() < 1e-6 && (sightings[0].distance_m - 1.0).abs() < 1e-6, "{sightings:?}");
    assert!((sightings[1].relevance - 0.5f32.powi(4)).abs() < 1e-6 && (sightings[1].distance_m - 1.4).abs() < 1e-6, "{sightings:?}");
    let mut expected = vec![0.0f32; CELLS];
    for col in 1..=3 {
        expected[2 * 7 + col] = 1.0;
    }
    expected[6 * 7] = 0.5f32.powi(4);
    for (i, (a, b)) in r.iter().zip(&expected).enumerate() {
        assert!((a - b).abs() < 1e-6, "cell {i}: {a} vs {b}");
    }
    // F_v's fifth statistic is the reach.
    let visual = policy::semantic_map(&[], &r, &Table, &goal).unwrap();
    assert_eq!(visual.len(), CELLS * (2 + 5));
    assert_eq!(visual[(2 * 7 + 1) * 7 + 6], 1.0);
    assert_eq!(visual[(2 * 7 + 4) * 7 + 6], 0.0);
}

#[test]
fn a_network_reads_the_reach_channel_only_if_its_config_says_so() {
    let dev = Device::Cpu;
    // A config written before the channel existed has no `reach`: it reads four statistics.
    let mut json = serde_json::to_value(small()).unwrap();
    json.as_object_mut().unwrap().remove("reach");
    let old: PolicyConfig = serde_json::from_value(json).unwrap();
    assert!(!old.reach && small().reach);
    for (c, reads) in [(old, false), (small(), true)] {
        let (p, _vm) = fresh(c.clone(), &dev, 0).unwrap();
        let (g, w) = (graph(&c, 0.0), WaypointInput { x: pattern(c.node_dim(), 3.0) });
        let mut v = pattern(CELLS * c.visual_dim(), 1.0);
        let a = p.features((&v, &g, &w, Memory::default()), false).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for cell in 0..CELLS {
            v[cell * c.visual_dim() + c.visual_dim() - 1] += 1.0;
        }
        let b = p.features((&v, &g, &w, Memory::default()), false).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a != b, reads, "reach {}: the last statistic {} the features", c.reach, if reads { "must change" } else { "must not change" });
    }
}
