//! Where a PPO minibatch step's time goes: forward, loss, backward, and the
//! optimiser (flatten gradients, clip, Adam, write back).
//!
//! `cargo run --release -p learner --example update_breakdown [MINIBATCH] [REPS]`

use std::time::Instant;

use actor::config::Config;
use candle_core::{Device, Tensor};
use learner::adam::{clip_global_norm, Adam};
use learner::loss::minibatch_loss;
use model::{ActorCritic, GraphBatch};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> anyhow::Result<()> {
    model::configure_threads();
    let mut args = std::env::args().skip(1);
    let mb: usize = args.next().map_or(2048, |a| a.parse().expect("MINIBATCH"));
    let reps: usize = args.next().map_or(20, |a| a.parse().expect("REPS"));
    let config = Config::default();
    let (nodes, att, n) = learner::bench::sample_graphs(&config, mb)?;
    let batch = GraphBatch::from_slices(&nodes, &att, n)?;
    let model = ActorCritic::new(&config.model)?;
    let dev = Device::Cpu;
    let actions = Tensor::from_vec(vec![0.1f32; 2 * mb], (mb, 2), &dev)?;
    let old = Tensor::from_vec(vec![-2.0f32; mb], mb, &dev)?;
    let adv = Tensor::from_vec((0..mb).map(|i| (i % 7) as f32 - 3.0).collect(), mb, &dev)?;
    let ret = Tensor::from_vec((0..mb).map(|i| (i % 11) as f32).collect(), mb, &dev)?;
    let mut adam = Adam::new(model.params.len(), 3e-4, 1e-5);
    let mut params = model.params.to_flat()?;
    let mut t = [0.0f64; 7];
    let readout = candle_core::Var::from_tensor(&model.encoder.typed().unwrap().forward(&batch)?.detach())?;
    for _ in 0..reps {
        let s0 = Instant::now();
        let gnn = model.encoder.typed().unwrap().forward(&batch)?;
        let s1 = Instant::now();
        drop(gnn);
        let out = model.forward(&batch)?;
        let log_prob = model.log_prob(&out.mean, &actions)?;
        let loss = minibatch_loss(&log_prob, &old, &adv, &out.value, &ret, 0.2, 0.5, None)?;
        let s2 = Instant::now();
        let grads = loss.loss.backward()?;
        let s3 = Instant::now();
        let mut flat = model.params.flat_grads(&grads)?;
        clip_global_norm(&mut flat, 0.5);
        adam.step(&mut params, &flat);
        model.params.set_flat(&params)?;
        let s4 = Instant::now();
        t[0] += (s1 - s0).as_secs_f64();
        t[1] += (s2 - s1).as_secs_f64();
        t[2] += (s3 - s2).as_secs_f64();
        t[3] += (s4 - s3).as_secs_f64();
        t[4] += (s4 - s1).as_secs_f64();
        let s5 = Instant::now();
        let g = model
            .encoder
            .typed()
            .unwrap()
            .forward(&batch)?
            .sum_all()?
            .backward()?;
        std::hint::black_box(g);
        t[5] += s5.elapsed().as_secs_f64();
        let s6 = Instant::now();
        let out = model.heads(readout.as_tensor())?;
        let log_prob = model.log_prob(&out.mean, &actions)?;
        let loss = minibatch_loss(&log_prob, &old, &adv, &out.value, &ret, 0.2, 0.5, None)?;
        std::hint::black_box(loss.loss.backward()?);
        t[6] += s6.elapsed().as_secs_f64();
    }
    let ms = |x: f64| 1e3 * x / reps as f64;
    println!("minibatch {mb}, {reps} reps, mean ms:");
    println!("  graph network forward alone   {:8.2}", ms(t[0]));
    println!("  full forward + loss           {:8.2}", ms(t[1]));
    println!("  backward                      {:8.2}", ms(t[2]));
    println!("  grads, clip, Adam, write back {:8.2}", ms(t[3]));
    println!("  step (all but the first line) {:8.2}", ms(t[4]));
    println!("  graph network forward+backward{:8.2}", ms(t[5]));
    println!("  heads + loss forward+backward {:8.2}", ms(t[6]));
    Ok(())
}
