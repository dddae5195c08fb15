//! The networks against their definitions evaluated edge by edge: FAM-HGNN
//! against Eqs. (16)-(19), each baseline of SPEC section 7 against its own.

use candle_core::Tensor;

use crate::encoder::Network;
use crate::fam_hgnn::Pass;
use crate::params::ParamSet;
use crate::{ActionSquash, ActorCritic, GraphBatch, ModelConfig, ModelKind, SAME_AS_ALONE};

fn node_type(i: usize) -> usize {
    i.min(2)
}

fn edge_type(src: usize, dst: usize) -> usize {
    match (node_type(src), node_type(dst)) {
        (0, 1) => 0,
        (1, 0) => 1,
        (0, 2) => 2,
        (2, 0) => 3,
        (1, 2) => 4,
        (2, 1) => 5,
        (2, 2) => 6,
        _ => unreachable!(),
    }
}

fn param(params: &ParamSet, name: &str) -> Vec<f64> {
    let p = params
        .iter()
        .find(|p| p.name == name)
        .unwrap_or_else(|| panic!("no {name}"));
    p.var
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .into_iter()
        .map(f64::from)
        .collect()
}

/// `W x + b` with `W` row-major `[out, in]`.
fn affine(w: &[f64], b: &[f64], x: &[f64]) -> Vec<f64> {
    let inp = x.len();
    (0..b.len())
        .map(|o| b[o] + (0..inp).map(|i| w[o * inp + i] * x[i]).sum::<f64>())
        .collect()
}

/// The graph network of one graph, message by message, straight from the paper.
fn reference_embedding(
    params: &ParamSet,
    sizes: &[usize],
    nodes: &[[f64; 6]],
    att: &[Vec<f64>],
) -> Vec<Vec<f64>> {
    let n = nodes.len();
    let mut h: Vec<Vec<f64>> = nodes.iter().map(|r| r.to_vec()).collect();
    for (l, &out) in sizes.iter().enumerate() {
        let mut next = vec![vec![0.0; out]; n];
        for u in 0..n {
            let mut m = vec![0.0; out];
            for v in (0..n).filter(|&v| v != u) {
                let c = edge_type(v, u);
                let msg = affine(
                    &param(params, &format!("gnn.{l}.msg.{c}.weight")),
                    &param(params, &format!("gnn.{l}.msg.{c}.bias")),
                    &h[v],
                );
                for k in 0..out {
                    m[k] += att[v][u] * msg[k];
                }
            }
            let p = node_type(u);
            let s = affine(
                &param(params, &format!("gnn.{l}.self.{p}.weight")),
                &param(params, &format!("gnn.{l}.self.{p}.bias")),
                &h[u],
            );
            next[u] = (0..out).map(|k| (m[k] + s[k]).max(0.0)).collect();
        }
        h = next;
    }
    h
}

fn reference_readout(h: &[Vec<f64>]) -> Vec<f64> {
    let f = h[0].len();
    let obs = &h[2..];
    let mut r = h[0].clone();
    r.extend(&h[1]);
    r.extend((0..f).map(|k| obs.iter().map(|o| o[k]).sum::<f64>() / obs.len() as f64));
    r.extend((0..f).map(|k| obs.iter().map(|o| o[k]).fold(f64::MIN, f64::max)));
    r.extend((0..f).map(|k| obs.iter().map(|o| o[k]).fold(f64::MAX, f64::min)));
    r
}

/// A small scene: robot, target, `n_obs` obstacles, and an arbitrary
/// attention (robot-target 1, diagonal 0).
/// Node features and `attention[src][dst]` of one graph.
type Scene = (Vec<[f64; 6]>, Vec<Vec<f64>>);

fn scene(n_obs: usize, salt: usize) -> Scene {
    let n = n_obs + 2;
    let v = |i: usize| ((i * 7919 + salt * 104729) % 1000) as f64 / 500.0 - 1.0;
    let mut nodes = vec![[v(1), v(2), v(3), v(4), 0.8, 0.6]];
    for i in 1..n {
        nodes.push([v(10 * i), v(10 * i + 1), 0.0, 0.0, 0.0, 0.0]);
    }
    let att = (0..n)
        .map(|s| {
            (0..n)
                .map(|d| match (s == d, node_type(s) + node_type(d) == 1) {
                    (true, _) => 0.0,
                    (false, true) => 1.0,
                    (false, false) => (v(100 + s * n + d) + 1.0) / 2.0,
                })
                .collect()
        })
        .collect();
    (nodes, att)
}

fn batch_of(scenes: &[Scene]) -> GraphBatch {
    let n = scenes[0].0.len();
    let nodes: Vec<f32> = scenes
        .iter()
        .flat_map(|(ns, _)| ns.iter().flatten().map(|&x| x as f32))
        .collect();
    let att: Vec<f32> = scenes
        .iter()
        .flat_map(|(_, a)| a.iter().flatten().map(|&x| x as f32))
        .collect();
    GraphBatch::from_slices(&nodes, &att, n).unwrap()
}

#[test]
fn the_graph_network_equals_the_edge_by_edge_definition() {
    let cfg = ModelConfig {
        init_seed: 3,
        ..ModelConfig::default()
    };
    let model = ActorCritic::new(&cfg).unwrap();
    // Non-zero biases, so that every bias term is exercised.
    let flat: Vec<f32> = model
        .params
        .to_flat()
        .unwrap()
        .iter()
        .enumerate()
        .map(|(i, w)| w + 0.01 * ((i % 5) as f32 - 2.0))
        .collect();
    model.params.set_flat(&flat).unwrap();
    for n_obs in [1, 3, 7] {
        let scenes: Vec<_> = (0..4).map(|s| scene(n_obs, s)).collect();
        let out = model
            .encoder
            .typed()
            .unwrap()
            .forward(&batch_of(&scenes), Pass::Train)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        for (g, (nodes, att)) in scenes.iter().enumerate() {
            let expected = reference_readout(&reference_embedding(&model.params, &cfg.gnn_sizes, nodes, att));
            assert_eq!(out[g].len(), 40);
            for (k, (&got, want)) in out[g].iter().zip(&expected).enumerate() {
                assert!(
                    (got as f64 - want).abs() < 1e-5,
                    "{n_obs} obstacles, graph {g}, readout[{k}]: {got} vs {want}"
                );
            }
        }
    }
}

#[test]
fn a_hand_computed_graph() {
    // One layer 6 -> 1, one obstacle; weights set by hand.
    let cfg = ModelConfig {
        gnn_sizes: vec![1],
        ..ModelConfig::default()
    };
    let model = ActorCritic::new(&cfg).unwrap();
    let mut flat = model.params.to_flat().unwrap();
    let names: Vec<(String, usize)> = model
        .params
        .iter()
        .map(|p| (p.name.clone(), p.var.elem_count()))
        .collect();
    let mut offset = 0;
    for (name, len) in &names {
        let values: Vec<f32> = match name.as_str() {
            // message weights read px only, with the edge type as the scale
            n if n.starts_with("gnn.0.msg.") && n.ends_with("weight") => {
                let c: f32 = n["gnn.0.msg.".len()..]
                    .split('.')
                    .next()
                    .unwrap()
                    .parse()
                    .unwrap();
                (0..*len).map(|i| if i == 0 { c + 1.0 } else { 0.0 }).collect()
            }
            n if n.starts_with("gnn.0.msg.") => vec![0.5; *len],
            // self-loops read py
            n if n.starts_with("gnn.0.self.") && n.ends_with("weight") => {
                (0..*len).map(|i| if i == 1 { 1.0 } else { 0.0 }).collect()
            }
            n if n.starts_with("gnn.0.self.") => vec![-0.25; *len],
            _ => flat[offset..offset + len].to_vec(),
        };
        flat[offset..offset + len].copy_from_slice(&values);
        offset += len;
    }
    model.params.set_flat(&flat).unwrap();
    // robot (1, 2), target (3, 4), obstacle (5, 6); y(o->r) = 0.5, y(r->o) = 0.25, y(t->o) = 0.75, y(o->t) = 0.1.
    let nodes = [
        [1.0, 2.0, 0.0, 0.0, 1.0, 0.0],
        [3.0, 4.0, 0.0, 0.0, 0.0, 0.0],
        [5.0, 6.0, 0.0, 0.0, 0.0, 0.0],
    ];
    let att = [[0.0, 1.0, 0.25], [1.0, 0.0, 0.75], [0.5, 0.1, 0.0]];
    let batch = GraphBatch::from_slices(
        &nodes.iter().flatten().copied().collect::<Vec<f32>>(),
        &att.iter().flatten().copied().collect::<Vec<f32>>(),
        3,
    )
    .unwrap();
    let out = model
        .encoder
        .typed()
        .unwrap()
        .forward(&batch, Pass::Train)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap()[0]
        .clone();
    // robot:    1 (2*3 + .5) [type 1] + .5 (4*5 + .5) [type 3] + 2 - .25 = 6.5 + 10.25 + 1.75 = 18.5
    // target:   1 (1*1 + .5) [type 0] + .1 (6*5 + .5) [type 5] + 4 - .25 = 1.5 + 3.05 + 3.75 = 8.3
    // obstacle: .25 (3*1 + .5) [type 2] + .75 (5*3 + .5) [type 4] + 6 - .25 = .875 + 11.625 + 5.75 = 18.25
    let expected = [18.5, 8.3, 18.25, 18.25, 18.25];
    for (got, want) in out.iter().zip(expected) {
        assert!((got - want).abs() < 1e-4, "{out:?}");
    }
}

#[test]
fn each_type_weight_reaches_only_its_own_messages() {
    let cfg = ModelConfig {
        gnn_sizes: vec![10],
        ..ModelConfig::default()
    };
    let model = ActorCritic::new(&cfg).unwrap();
    let batch = batch_of(&[scene(3, 1)]);
    let base = model.encoder.typed().unwrap().embed(&batch).unwrap();
    let flat = model.params.to_flat().unwrap();
    let rows = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    // The destination node type each weight's messages arrive at.
    let receivers = [(0, 1), (1, 0), (2, 2), (3, 0), (4, 2), (5, 1), (6, 2)];
    let perturb = |name: &str| {
        let mut f = flat.clone();
        let mut offset = 0;
        for p in model.params.iter() {
            if p.name == name {
                for v in &mut f[offset..offset + p.var.elem_count()] {
                    *v += 0.3;
                }
            }
            offset += p.var.elem_count();
        }
        model.params.set_flat(&f).unwrap();
        let e = model.encoder.typed().unwrap().embed(&batch).unwrap();
        model.params.set_flat(&flat).unwrap();
        [
            rows(&e.robot) != rows(&base.robot),
            rows(&e.target) != rows(&base.target),
            rows(&e.obstacles) != rows(&base.obstacles),
        ]
    };
    for (c, dst) in receivers {
        let changed = perturb(&format!("gnn.0.msg.{c}.weight"));
        let expected: Vec<bool> = (0..3).map(|t| t == dst).collect();
        assert_eq!(changed.to_vec(), expected, "edge type {c}");
    }
    for p in 0..3 {
        let changed = perturb(&format!("gnn.0.self.{p}.weight"));
        let expected: Vec<bool> = (0..3).map(|t| t == p).collect();
        assert_eq!(changed.to_vec(), expected, "node type {p}");
    }
}

#[test]
fn hgnn_ignores_the_attention_and_fam_hgnn_does_not() {
    let scenes = [scene(4, 2)];
    let mut flipped = scenes.clone();
    for row in &mut flipped[0].1 {
        for a in row.iter_mut() {
            *a *= 0.5;
        }
    }
    for (kind, same) in [(ModelKind::Hgnn, true), (ModelKind::FamHgnn, false)] {
        let model = ActorCritic::new(&ModelConfig {
            kind,
            ..ModelConfig::default()
        })
        .unwrap();
        let a = model
            .encoder
            .typed()
            .unwrap()
            .forward(&batch_of(&scenes), Pass::Train)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let b = model
            .encoder
            .typed()
            .unwrap()
            .forward(&batch_of(&flipped), Pass::Train)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(a == b, same, "{kind:?}");
    }
}

#[test]
fn the_heads_and_the_log_prob() {
    let model = ActorCritic::new(&ModelConfig::default()).unwrap();
    let batch = batch_of(&[scene(2, 0), scene(2, 1), scene(2, 2)]);
    let out = model.forward(&batch).unwrap();
    assert_eq!(out.mean.dims(), &[3, 2]);
    assert_eq!(out.value.dims(), &[3]);
    // log N(a; mu, 1) summed over two dims, with log_std = 0.
    let mean = Tensor::new(&[[0.0f32, 1.0]], &candle_core::Device::Cpu).unwrap();
    let act = Tensor::new(&[[1.0f32, -1.0]], &candle_core::Device::Cpu).unwrap();
    let lp = model.log_prob(&mean, &act).unwrap().to_vec1::<f32>().unwrap()[0];
    let expected = -0.5 * (1.0 + 4.0) - 2.0 * 0.918_938_5;
    assert!((lp - expected).abs() < 1e-5, "{lp} vs {expected}");
}

/// The tanh-squashed policy's log-density, by hand: the Gaussian's at `u`
/// less `sum ln(1 - tanh(u)^2)`, the same in the learner's tensor form and in
/// the actor's `gaussian_sample`, and finite far into tanh's tails.
#[test]
fn the_tanh_squashed_log_prob_is_the_gaussian_s_less_the_log_det() {
    let model = ActorCritic::new(&ModelConfig {
        squash: ActionSquash::Tanh,
        ..ModelConfig::default()
    })
    .unwrap();
    let (mean, u) = ([0.0f32, 1.0], [1.0f32, -1.0]);
    let by_hand: f64 = (0..2)
        .map(|k| {
            let (m, x) = (mean[k] as f64, u[k] as f64);
            -0.5 * (x - m).powi(2) - 0.5 * (2.0 * std::f64::consts::PI).ln() - (1.0 - x.tanh().powi(2)).ln()
        })
        .sum();
    let dev = candle_core::Device::Cpu;
    let lp = model
        .log_prob(
            &Tensor::new(&[mean], &dev).unwrap(),
            &Tensor::new(&[u], &dev).unwrap(),
        )
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()[0];
    assert!((lp as f64 - by_hand).abs() < 1e-5, "{lp} against {by_hand}");
    let noise = [u[0] - mean[0], u[1] - mean[1]];
    let (sample, sampled_lp) = crate::gaussian_sample(mean, [0.0; 2], noise, ActionSquash::Tanh);
    assert_eq!(sample, u);
    assert!((sampled_lp - lp).abs() < 1e-5, "{sampled_lp} against {lp}");
    assert_eq!(ActionSquash::Tanh.apply(u), [1.0f32.tanh(), (-1.0f32).tanh()]);
    // ln(1 - tanh(u)^2) -> 2 ln 2 - 2|u| in the tails; 1 - tanh^2 is 0 in f32 there.
    let tail = ActionSquash::Tanh.log_det([30.0, -30.0]);
    assert!(
        (tail - 2.0 * (2.0 * std::f32::consts::LN_2 - 60.0)).abs() < 1e-3,
        "{tail}"
    );
    assert_eq!(ActionSquash::Clip.log_det([30.0, -30.0]), 0.0);
}

/// The squashed density is a density of the command: over `(-1, 1)^2` it
/// integrates to 1 (the midpoint rule, for a mean and spread of its own).
#[test]
fn the_tanh_squashed_density_integrates_to_one_over_the_commands() {
    let (mean, log_std) = ([0.3f32, -0.8], [-0.4f32, 0.2]);
    let cells = 800;
    let h = 2.0 / cells as f64;
    let mut total = 0.0f64;
    for i in 0..cells {
        for j in 0..cells {
            let a = [-1.0 + (i as f64 + 0.5) * h, -1.0 + (j as f64 + 0.5) * h];
            let u = [a[0].atanh() as f32, a[1].atanh() as f32];
            let noise = [
                (u[0] - mean[0]) / log_std[0].exp(),
                (u[1] - mean[1]) / log_std[1].exp(),
            ];
            let (_, lp) = crate::gaussian_sample(mean, log_std, noise, ActionSquash::Tanh);
            total += (lp as f64).exp() * h * h;
        }
    }
    assert!((total - 1.0).abs() < 2e-3, "{total}");
}

#[test]
fn the_fused_heads_equal_the_op_by_op_ones_in_value_and_gradient() {
    let dev = candle_core::Device::Cpu;
    for head_sizes in [vec![64], vec![5, 3]] {
        // Nudged off the zero biases, so that every term shows.
        let model = nudged(ModelKind::FamHgnn, |c| c.head_sizes = head_sizes);
        // 13 rows of features, some far into tanh's flat tails.
        let x: Vec<f32> = (0..13 * 40)
            .map(|i| ((i * 37) % 41) as f32 * 0.15 - 3.0)
            .collect();
        let features = candle_core::Var::from_vec(x, (13, 40), &dev).unwrap();
        let weights =
            Tensor::from_vec((0..39).map(|i| (i % 7) as f32 - 3.0).collect(), (13, 3), &dev).unwrap();
        let run = |fused: bool| {
            let out = if fused {
                model.heads(features.as_tensor())
            } else {
                model.heads_unfused(features.as_tensor())
            }
            .unwrap();
            let both = Tensor::cat(&[out.mean, out.value.unsqueeze(1).unwrap()], 1).unwrap();
            let grads = (&both * &weights).unwrap().sum_all().unwrap().backward().unwrap();
            let dx = grads.get(features.as_tensor()).unwrap().flatten_all().unwrap();
            (
                both.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                model.params.flat_grads(&grads).unwrap(),
                dx.to_vec1::<f32>().unwrap(),
            )
        };
        let (fused, reference) = (run(true), run(false));
        // The same kernel in the same order: the values agree exactly.
        assert_eq!(fused.0, reference.0);
        for (what, a, b) in [
            ("parameter", &fused.1, &reference.1),
            ("input", &fused.2, &reference.2),
        ] {
            let scale = b.iter().fold(1.0f32, |m, g| m.max(g.abs()));
            let nonzero = a.iter().filter(|g| g.abs() > 1e-6).count();
            assert!(nonzero > 200, "{what} gradients: only {nonzero} nonzero");
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                assert!((x - y).abs() < 1e-5 * scale, "{what} gradient {i}: {x} vs {y}");
            }
        }
    }
}

#[test]
fn the_parameter_layout_is_fixed_by_the_config() {
    let a = ActorCritic::new(&ModelConfig::default()).unwrap();
    let b = ActorCritic::new(&ModelConfig::default()).unwrap();
    assert_eq!(a.params.layout_hash(), b.params.layout_hash());
    assert_eq!(a.params.to_flat().unwrap(), b.params.to_flat().unwrap());
    let c = ActorCritic::new(&ModelConfig {
        gnn_sizes: vec![12, 8],
        ..ModelConfig::default()
    })
    .unwrap();
    assert_ne!(a.params.layout_hash(), c.params.layout_hash());
    // 2 layers x (7 + 3) weights and biases, 2 x 2 head layers, log_std.
    assert_eq!(a.params.iter().count(), 2 * 10 * 2 + 2 * 2 * 2 + 1);
}

#[test]
fn the_fused_networks_equal_the_op_by_op_ones_in_value_and_gradient() {
    for (kind, activation, sizes) in [
        (ModelKind::FamHgnn, crate::Activation::Relu, vec![10, 8]),
        (ModelKind::FamHgnn, crate::Activation::Tanh, vec![5, 7, 4]),
        (ModelKind::Rgcn, crate::Activation::Relu, vec![10, 8]),
        (ModelKind::FamRgcn, crate::Activation::Tanh, vec![6, 4]),
        (ModelKind::Gcn, crate::Activation::Relu, vec![10, 8]),
        (ModelKind::FamGcn, crate::Activation::Relu, vec![10, 8]),
        (ModelKind::FamGcn, crate::Activation::Tanh, vec![5, 7, 4]),
        (ModelKind::Gat, crate::Activation::Relu, vec![10, 8]),
        (ModelKind::Gat, crate::Activation::Tanh, vec![5, 7, 4]),
    ] {
        let cfg = ModelConfig {
            kind,
            activation,
            gnn_sizes: sizes,
            init_seed: 11,
            ..ModelConfig::default()
        };
        let model = ActorCritic::new(&cfg).unwrap();
        let flat: Vec<f32> = model
            .params
            .to_flat()
            .unwrap()
            .iter()
            .enumerate()
            .map(|(i, w)| w + 0.02 * ((i % 7) as f32 - 3.0))
            .collect();
        model.params.set_flat(&flat).unwrap();
        for n_obs in [1, 4, 7] {
            // 11 graphs: one whole group of eight lanes and a partial one.
            let scenes: Vec<_> = (0..11).map(|s| scene(n_obs, s + 3)).collect();
            let batch = batch_of(&scenes);
            let (fused, reference) = match &model.encoder.network {
                Network::Typed(g) => (g.forward(&batch, Pass::Train), g.forward_unfused(&batch)),
                Network::Gcn(g) => (g.forward(&batch, Pass::Train), g.forward_unfused(&batch)),
                Network::Gat(g) => (g.forward(&batch, Pass::Train), g.forward_unfused(&batch)),
                _ => unreachable!("a fused network"),
            };
            let (fused, reference) = (fused.unwrap(), reference.unwrap());
            let (a, b) = (
                fused.to_vec2::<f32>().unwrap(),
                reference.to_vec2::<f32>().unwrap(),
            );
            for (ra, rb) in a.iter().zip(&b) {
                for (x, y) in ra.iter().zip(rb) {
                    assert!((x - y).abs() < 1e-5, "{activation:?} {n_obs}: {x} vs {y}");
                }
            }
            // Gradients of a weighted sum of the readout.
            let w: Vec<f32> = (0..a.len() * a[0].len())
                .map(|i| ((i % 5) as f32 - 1.0) * 0.3)
                .collect();
            let w = Tensor::from_vec(w, fused.shape(), &candle_core::Device::Cpu).unwrap();
            let grads_of = |out: &Tensor| {
                let loss = (out * &w).unwrap().sum_all().unwrap();
                model.params.flat_grads(&loss.backward().unwrap()).unwrap()
            };
            let (ga, gb) = (grads_of(&fused), grads_of(&reference));
            // Tensor by tensor, each against its own largest gradient, so
            // that a small tensor's (an attention vector's) counts as much
            // as the heads'. With ReLU a pre-activation within rounding of
            // zero may fall on either side of the kink in the two networks
            // (GCN's and GAT's forward differ from the op-by-op one in last
            // bits), moving a gradient by one term: a looser bound there;
            // tanh has no kink, and a tight one.
            // A tensor whose gradient sums to about zero is held to a
            // thousandth of the largest gradient anywhere.
            let relative = match activation {
                crate::Activation::Relu => 1e-3f32,
                crate::Activation::Tanh => 1e-4,
            };
            let floor = 1e-3 * gb.iter().fold(0.0f32, |m, g| m.max(g.abs()));
            let mut at = 0;
            for p in model.params.iter() {
                let len = p.var.elem_count();
                let (ta, tb) = (&ga[at..at + len], &gb[at..at + len]);
                let scale = tb.iter().fold(floor, |m, g| m.max(g.abs()));
                for (i, (x, y)) in ta.iter().zip(tb).enumerate() {
                    assert!(
                        (x - y).abs() < relative * scale,
                        "{kind:?} {activation:?} {n_obs} obstacles, d/d{}[{i}]: {x} vs {y}",
                        p.name
                    );
                }
                at += len;
            }
        }
    }
}

// ---- The baselines of SPEC section 7, each against its own definition. ----

/// A model of `kind` with every parameter nudged off its initial value (so
/// that zero biases do not hide a term).
/// An actor's forward pass (`act`, the parameters as plain values) gives
/// the training pass's numbers bit for bit, for every network, with and
/// without the input's normalisation, and follows the weights when they
/// change.
#[test]
fn acting_gives_the_training_pass_s_numbers_exactly() {
    for kind in ModelKind::ALL {
        for normalize in [false, true] {
            let model = nudged(kind, |c| {
                c.normalize_observations = normalize;
                c.mlp_obstacles = 4;
            });
            let batch = batch_of(&(0..11).map(|s| scene(4, s)).collect::<Vec<_>>());
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let check = |model: &ActorCritic| {
                let out = model.forward(&batch).unwrap();
                let (means, values) = model.act(&batch).unwrap();
                let trained: Vec<f32> = out.mean.flatten_all().unwrap().to_vec1().unwrap();
                let acted: Vec<f32> = means.iter().flatten().copied().collect();
                assert_eq!(bits(&acted), bits(&trained), "{kind:?}: means");
                assert_eq!(
                    bits(&values),
                    bits(&out.value.to_vec1::<f32>().unwrap()),
                    "{kind:?}: values"
                );
                acted
            };
            let before = check(&model);
            let flat: Vec<f32> = model.params.to_flat().unwrap().iter().map(|w| w * 1.1).collect();
            model.params.set_flat(&flat).unwrap();
            assert_ne!(check(&model), before, "{kind:?}: the weights changed");
        }
    }
}

/// Up to [`SAME_AS_ALONE`] graphs, a batch gives each graph the bits it gets
/// alone, at any place in the batch: an evaluation that batches that many
/// episodes plays every episode as a one-at-a-time evaluation does.
#[test]
fn up_to_a_few_graphs_act_as_each_does_alone() {
    for kind in ModelKind::ALL {
        let model = nudged(kind, |c| c.mlp_obstacles = 5);
        let scenes: Vec<_> = (0..9).map(|s| scene(5, s)).collect();
        let bits = |(m, v): (Vec<[f32; 2]>, Vec<f32>)| {
            m.into_iter()
                .zip(v)
                .map(|(m, v)| [m[0].to_bits(), m[1].to_bits(), v.to_bits()])
                .collect::<Vec<_>>()
        };
        let alone: Vec<_> = scenes
            .iter()
            .map(|s| bits(model.act(&batch_of(std::slice::from_ref(s))).unwrap())[0])
            .collect();
        for size in 2..=SAME_AS_ALONE {
            for first in 0..=scenes.len() - size {
                let batch = bits(model.act(&batch_of(&scenes[first..first + size])).unwrap());
                assert_eq!(
                    batch,
                    alone[first..first + size],
                    "{kind:?}: {size} graphs from {first}"
                );
            }
        }
    }
}

fn nudged(kind: ModelKind, extra: impl FnOnce(&mut ModelConfig)) -> ActorCritic {
    let mut cfg = ModelConfig {
        kind,
        init_seed: 5,
        ..ModelConfig::default()
    };
    extra(&mut cfg);
    let model = ActorCritic::new(&cfg).unwrap();
    let flat: Vec<f32> = model
        .params
        .to_flat()
        .unwrap()
        .iter()
        .enumerate()
        .map(|(i, w)| w + 0.01 * ((i % 5) as f32 - 2.0))
        .collect();
    model.params.set_flat(&flat).unwrap();
    model
}

fn assert_close(got: &Tensor, want: &[Vec<f64>], what: &str) {
    let got = got.to_vec2::<f32>().unwrap();
    assert_eq!(got.len(), want.len(), "{what}: rows");
    for (g, (row, wrow)) in got.iter().zip(want).enumerate() {
        assert_eq!(row.len(), wrow.len(), "{what}: width");
        for (k, (x, y)) in row.iter().zip(wrow).enumerate() {
            assert!(
                (*x as f64 - y).abs() < 1e-4,
                "{what}: graph {g}, [{k}]: {x} vs {y}"
            );
        }
    }
}

/// R-GCN, edge by edge: `relu(W_0 h_u + b_0 + sum_v w_vu W_r(v,u) h_v)`
/// with `w_vu = 1 / |N_r(u)|` or FAM's `y_vu`.
fn reference_rgcn(params: &ParamSet, sizes: &[usize], (nodes, att): &Scene, fam: bool) -> Vec<Vec<f64>> {
    let n = nodes.len();
    let n_obs = (n - 2) as f64;
    let mut h: Vec<Vec<f64>> = nodes.iter().map(|r| r.to_vec()).collect();
    for (l, &out) in sizes.iter().enumerate() {
        let zero = vec![0.0; out];
        let mut next = Vec::new();
        for u in 0..n {
            let mut m = affine(
                &param(params, &format!("gnn.{l}.self.weight")),
                &param(params, &format!("gnn.{l}.self.bias")),
                &h[u],
            );
            for v in (0..n).filter(|&v| v != u) {
                let c = edge_type(v, u);
                let weight = if fam {
                    att[v][u]
                } else {
                    match (node_type(v), node_type(u)) {
                        (2, 2) => 1.0 / (n_obs - 1.0),
                        (2, _) => 1.0 / n_obs,
                        _ => 1.0,
                    }
                };
                let msg = affine(&param(params, &format!("gnn.{l}.rel.{c}.weight")), &zero, &h[v]);
                for k in 0..out {
                    m[k] += weight * msg[k];
                }
            }
            next.push(m.iter().map(|x| x.max(0.0)).collect());
        }
        h = next;
    }
    h
}

#[test]
fn rgcn_and_fam_rgcn_equal_their_edge_by_edge_definitions() {
    for (kind, fam) in [(ModelKind::Rgcn, false), (ModelKind::FamRgcn, true)] {
        let model = nudged(kind, |_| {});
        for n_obs in [2, 5] {
            let scenes: Vec<_> = (0..3).map(|s| scene(n_obs, s + 1)).collect();
            let want: Vec<Vec<f64>> = scenes
                .iter()
                .map(|sc| reference_readout(&reference_rgcn(&model.params, &[10, 8], sc, fam)))
                .collect();
            let got = model.encoder.forward(&batch_of(&scenes), Pass::Train).unwrap();
            assert_close(&got, &want, &format!("{kind:?}, {n_obs} obstacles"));
        }
    }
}

/// GCN, node by node: `relu(b + sum_v norm_vu W h_v)` with
/// `norm_vu = a_vu / sqrt(d_v d_u)`, `a` the adjacency with self-loops.
fn reference_gcn(params: &ParamSet, sizes: &[usize], (nodes, att): &Scene, fam: bool) -> Vec<Vec<f64>> {
    let n = nodes.len();
    let a = |v: usize, u: usize| {
        if v == u {
            1.0
        } else if fam {
            att[v][u]
        } else {
            1.0
        }
    };
    let d: Vec<f64> = (0..n).map(|u| (0..n).map(|v| a(v, u)).sum()).collect();
    let mut h: Vec<Vec<f64>> = nodes.iter().map(|r| r.to_vec()).collect();
    for (l, &out) in sizes.iter().enumerate() {
        let (w, b) = (
            param(params, &format!("gcn.{l}.weight")),
            param(params, &format!("gcn.{l}.bias")),
        );
        let zero = vec![0.0; out];
        let next = (0..n)
            .map(|u| {
                let mut m = b.clone();
                for v in 0..n {
                    let wh = affine(&w, &zero, &h[v]);
                    for k in 0..out {
                        m[k] += a(v, u) / (d[v] * d[u]).sqrt() * wh[k];
                    }
                }
                m.iter().map(|x| x.max(0.0)).collect()
            })
            .collect();
        h = next;
    }
    h
}

#[test]
fn gcn_and_fam_gcn_equal_their_node_by_node_definitions() {
    for (kind, fam) in [(ModelKind::Gcn, false), (ModelKind::FamGcn, true)] {
        let model = nudged(kind, |_| {});
        for n_obs in [1, 4] {
            let scenes: Vec<_> = (0..3).map(|s| scene(n_obs, s + 7)).collect();
            let want: Vec<Vec<f64>> = scenes
                .iter()
                .map(|sc| reference_readout(&reference_gcn(&model.params, &[10, 8], sc, fam)))
                .collect();
            let got = model.encoder.forward(&batch_of(&scenes), Pass::Train).unwrap();
            assert_close(&got, &want, &format!("{kind:?}, {n_obs} obstacles"));
        }
    }
}

/// GAT, head by head: scores `leaky(a_src . z_v + a_dst . z_u)`, a softmax
/// over every source `v` (the node itself included), hidden layers
/// concatenating the heads, the last averaging them.
fn reference_gat(params: &ParamSet, sizes: &[usize], heads: usize, nodes: &[[f64; 6]]) -> Vec<Vec<f64>> {
    let n = nodes.len();
    let mut h: Vec<Vec<f64>> = nodes.iter().map(|r| r.to_vec()).collect();
    for (l, &out) in sizes.iter().enumerate() {
        let last = l + 1 == sizes.len();
        let w = param(params, &format!("gat.{l}.weight"));
        let (a_src, a_dst) = (
            param(params, &format!("gat.{l}.att_src")),
            param(params, &format!("gat.{l}.att_dst")),
        );
        let bias = param(params, &format!("gat.{l}.bias"));
        let zero = vec![0.0; heads * out];
        let z: Vec<Vec<f64>> = h.iter().map(|x| affine(&w, &zero, x)).collect();
        let dot =
            |a: &[f64], k: usize, v: usize| (0..out).map(|j| a[k * out + j] * z[v][k * out + j]).sum::<f64>();
        let mut next = Vec::new();
        for u in 0..n {
            let mut per_head = vec![vec![0.0; out]; heads];
            for (k, acc) in per_head.iter_mut().enumerate() {
                let e: Vec<f64> = (0..n)
                    .map(|v| {
                        let s = dot(&a_src, k, v) + dot(&a_dst, k, u);
                        if s > 0.0 {
                            s
                        } else {
                            0.2 * s
                        }
                    })
                    .collect();
                let top = e.iter().cloned().fold(f64::MIN, f64::max);
                let total: f64 = e.iter().map(|x| (x - top).exp()).sum();
                for v in 0..n {
                    let alpha = (e[v] - top).exp() / total;
                    for j in 0..out {
                        acc[j] += alpha * z[v][k * out + j];
                    }
                }
            }
            let merged: Vec<f64> = if last {
                (0..out)
                    .map(|j| per_head.iter().map(|p| p[j]).sum::<f64>() / heads as f64)
                    .collect()
            } else {
                per_head.concat()
            };
            next.push(merged.iter().zip(&bias).map(|(x, b)| (x + b).max(0.0)).collect());
        }
        h = next;
    }
    h
}

#[test]
fn gat_equals_its_head_by_head_definition() {
    let model = nudged(ModelKind::Gat, |_| {});
    for n_obs in [1, 3] {
        let scenes: Vec<_> = (0..3).map(|s| scene(n_obs, s + 11)).collect();
        let want: Vec<Vec<f64>> = scenes
            .iter()
            .map(|(nodes, _)| reference_readout(&reference_gat(&model.params, &[10, 8], 3, nodes)))
            .collect();
        let got = model.encoder.forward(&batch_of(&scenes), Pass::Train).unwrap();
        assert_close(&got, &want, &format!("GAT, {n_obs} obstacles"));
    }
}

#[test]
fn the_mlp_baseline_is_a_tanh_network_of_the_flat_features_and_refuses_other_sizes() {
    let model = nudged(ModelKind::Mlp, |c| c.mlp_obstacles = 3);
    let scenes: Vec<_> = (0..2).map(|s| scene(3, s + 2)).collect();
    let want: Vec<Vec<f64>> = scenes
        .iter()
        .map(|(nodes, _)| {
            let mut x: Vec<f64> = nodes.iter().flatten().copied().collect();
            for l in 0..2 {
                x = affine(
                    &param(&model.params, &format!("mlp.{l}.weight")),
                    &param(&model.params, &format!("mlp.{l}.bias")),
                    &x,
                )
                .iter()
                .map(|v| v.tanh())
                .collect();
            }
            x
        })
        .collect();
    let got = model.encoder.forward(&batch_of(&scenes), Pass::Train).unwrap();
    assert_close(&got, &want, "MLP");
    let err = model
        .encoder
        .forward(&batch_of(&[scene(4, 1)]), Pass::Train)
        .unwrap_err()
        .to_string();
    assert!(err.contains("exactly 3 obstacles"), "{err}");
}

#[test]
fn each_readout_keeps_its_blocks_of_eq19() {
    let scenes: Vec<_> = (0..2).map(|s| scene(4, s + 5)).collect();
    let full = nudged(ModelKind::FamHgnn, |_| {})
        .encoder
        .forward(&batch_of(&scenes), Pass::Train)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    for (readout, from, width) in [
        (crate::Readout::RobotTarget, 0, 16),
        (crate::Readout::Mean, 16, 8),
        (crate::Readout::Max, 24, 8),
        (crate::Readout::Min, 32, 8),
    ] {
        let model = nudged(ModelKind::FamHgnn, |c| c.readout = readout);
        assert_eq!(model.encoder.out_dim(), width);
        let got = model.encoder.forward(&batch_of(&scenes), Pass::Train).unwrap();
        let want: Vec<Vec<f64>> = full
            .iter()
            .map(|r| r[from..from + width].iter().map(|&x| x as f64).collect())
            .collect();
        assert_close(&got, &want, &format!("{readout:?}"));
        // The heads take the narrower input, and the whole model runs.
        let (means, values): (Vec<[f32; 2]>, Vec<f32>) = scenes
            .iter()
            .map(|s| {
                let (m, v) = model.act(&batch_of(std::slice::from_ref(s))).unwrap();
                (m[0], v[0])
            })
            .unzip();
        assert_eq!((means.len(), values.len()), (2, 2));
    }
}

#[test]
fn every_model_trains_end_to_end_gradients_reach_every_parameter() {
    for kind in ModelKind::ALL {
        let model = nudged(kind, |c| c.mlp_obstacles = 3);
        let scenes: Vec<_> = (0..9).map(|s| scene(3, s + 1)).collect();
        let out = model.forward(&batch_of(&scenes)).unwrap();
        let loss = (out.mean.sqr().unwrap().sum_all().unwrap() + out.value.sum_all().unwrap()).unwrap();
        let grads = loss.backward().unwrap();
        for p in model.params.iter().filter(|p| p.name != "log_std") {
            let g = grads
                .get(p.var.as_tensor())
                .unwrap_or_else(|| panic!("{kind:?}: no gradient for {}", p.name));
            let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(norm > 0.0, "{kind:?}: zero gradient for {}", p.name);
        }
    }
}
