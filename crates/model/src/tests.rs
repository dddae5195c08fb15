//! The network against Eqs. (16)-(19) evaluated edge by edge.

use candle_core::Tensor;

use crate::params::ParamSet;
use crate::{ActorCritic, GraphBatch, ModelConfig, ModelKind};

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
            .gnn
            .forward(&batch_of(&scenes))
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
    let out = model.gnn.forward(&batch).unwrap().to_vec2::<f32>().unwrap()[0].clone();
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
    let base = model.gnn.embed(&batch).unwrap();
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
        let e = model.gnn.embed(&batch).unwrap();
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
            .gnn
            .forward(&batch_of(&scenes))
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let b = model
            .gnn
            .forward(&batch_of(&flipped))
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
fn the_fused_network_equals_the_op_by_op_one_in_value_and_gradient() {
    for (activation, sizes) in [
        (crate::Activation::Relu, vec![10, 8]),
        (crate::Activation::Tanh, vec![5, 7, 4]),
    ] {
        let cfg = ModelConfig {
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
            let fused = model.gnn.forward(&batch).unwrap();
            let reference = model.gnn.forward_unfused(&batch).unwrap();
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
                .map(|i| ((i % 5) as f32 - 2.0) * 0.3)
                .collect();
            let w = Tensor::from_vec(w, fused.shape(), &candle_core::Device::Cpu).unwrap();
            let grads_of = |out: &Tensor| {
                let loss = (out * &w).unwrap().sum_all().unwrap();
                model.params.flat_grads(&loss.backward().unwrap()).unwrap()
            };
            let (ga, gb) = (grads_of(&fused), grads_of(&reference));
            let scale = gb.iter().fold(0.0f32, |m, g| m.max(g.abs())).max(1.0);
            for (i, (x, y)) in ga.iter().zip(&gb).enumerate() {
                assert!(
                    (x - y).abs() < 1e-4 * scale,
                    "{activation:?} {n_obs} obstacles, d/dp[{i}]: {x} vs {y}"
                );
            }
        }
    }
}
