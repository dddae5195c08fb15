//! Why the learner keeps its own Adam: the optimiser step of the paper's
//! model through `candle_nn::AdamW` (weight decay 0, which is Adam) against
//! the flat-vector [`learner::ppo::adam::Adam`] with the global-norm clip
//! PPO needs first, on the same gradients.
//!
//! `cargo run --release -p learner --example candle_nn_adam [REPS]`

use std::time::Instant;

use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use learner::ppo::adam::{clip_global_norm, Adam};
use learner::stats::median;
use model::config::Config;
use model::ActorCritic;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> anyhow::Result<()> {
    model::configure_threads();
    let reps: usize = std::env::args().nth(1).map_or(200, |a| a.parse().expect("REPS"));
    let config = Config::default();
    let model = ActorCritic::new(&config.model)?;
    let (nodes, att, n) = learner::bench::update::sample_graphs(&config, 2048)?;
    let batch = model::GraphBatch::from_slices(&nodes, &att, n)?;
    let out = model.forward(&batch)?;
    let loss = (out.mean.sqr()?.sum_all()? + out.value.sqr()?.sum_all()?)?;
    let grads = loss.backward()?;

    // candle-nn: per-tensor ops on every Var (the clip would need its own pass too).
    let vars: Vec<_> = model.params.iter().map(|p| p.var.clone()).collect();
    let mut adamw = AdamW::new(
        vars,
        ParamsAdamW {
            lr: 3e-4,
            eps: 1e-5,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let candle_nn_us: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            adamw.step(&grads).map(|_| t.elapsed().as_secs_f64() * 1e6)
        })
        .collect::<candle_core::Result<_>>()?;

    // Ours: flatten, clip, one pass of Adam, write back.
    let mut adam = Adam::new(model.params.len(), 3e-4, 1e-5);
    let mut params = model.params.to_flat()?;
    let flat_us: Vec<f64> = (0..reps)
        .map(|_| -> anyhow::Result<f64> {
            let t = Instant::now();
            let mut flat = model.params.flat_grads(&grads)?;
            clip_global_norm(&mut flat, 0.5);
            adam.step(&mut params, &flat);
            model.params.set_flat(&params)?;
            Ok(t.elapsed().as_secs_f64() * 1e6)
        })
        .collect::<anyhow::Result<_>>()?;
    println!(
        "{} tensors, {} parameters; optimiser step, median of {reps}: candle_nn::AdamW {:.0} us, \
         flat Adam with clip and write-back {:.0} us",
        model.params.iter().count(),
        model.params.len(),
        median(&candle_nn_us),
        median(&flat_us)
    );
    Ok(())
}
