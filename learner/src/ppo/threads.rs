//! The one way the update runs work on several threads: a share each.

use std::sync::{Arc, Mutex};

/// `f` of every item, the first on this thread and each other on a worker
/// of its own, the results in the items' order. The workers are kept for
/// the process (one per other item): threads spawned anew for
/// each minibatch started every step with their allocator's caches cold.
/// A candle op run on a worker that parallelises itself does so on that
/// worker's pool, as it would on a thread of its own.
pub fn each_on_a_thread<I: Sync, T: Send>(items: &[I], f: impl Fn(&I) -> T + Sync) -> Vec<T> {
    let Some((first, others)) = items.split_first() else {
        return Vec::new();
    };
    if others.is_empty() {
        return vec![f(first)];
    }
    let rest: Vec<Mutex<Option<T>>> = others.iter().map(|_| Mutex::new(None)).collect();
    let mut head = None;
    workers(others.len()).in_place_scope(|scope| {
        // Once on every worker: worker k takes item k + 1.
        scope.spawn_broadcast(|_, worker| {
            let k = worker.index();
            let out = f(&others[k]);
            *rest[k].lock().expect("a share's slot") = Some(out);
        });
        head = Some(f(first));
    });
    let rest = rest.into_iter().map(|slot| {
        slot.into_inner()
            .expect("a share's slot")
            .expect("every worker ran")
    });
    head.into_iter().chain(rest).collect()
}

/// The process's pool of `n` workers, built on first use.
fn workers(n: usize) -> Arc<rayon::ThreadPool> {
    static POOLS: Mutex<Vec<(usize, Arc<rayon::ThreadPool>)>> = Mutex::new(Vec::new());
    let mut pools = POOLS.lock().expect("the pools' lock");
    if let Some((_, workers)) = pools.iter().find(|(size, _)| *size == n) {
        return workers.clone();
    }
    let workers = rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .thread_name(|k| format!("share-{}", k + 1))
        .start_handler(|_| block_stop_signals())
        .build()
        .expect("the share workers");
    let workers = Arc::new(workers);
    pools.push((n, workers.clone()));
    workers
}

/// Keeps Ctrl-C, SIGTERM and SIGHUP off this thread: the process's
/// threads that wait for them, or are stopped by them, take them, as before
/// the workers existed.
fn block_stop_signals() {
    // SAFETY: the set is initialised by sigemptyset before use, and
    // pthread_sigmask only changes this thread's mask.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for signal in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
            libc::sigaddset(&mut set, signal);
        }
        libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_item_s_result_comes_back_in_order_each_from_its_own_thread() {
        let items: Vec<u64> = (0..5).collect();
        let out = each_on_a_thread(&items, |&k| (k * k, std::thread::current().id()));
        assert_eq!(out.iter().map(|o| o.0).collect::<Vec<_>>(), [0, 1, 4, 9, 16]);
        assert_eq!(out[0].1, std::thread::current().id(), "the first runs here");
        let mut ids: Vec<_> = out.iter().map(|o| format!("{:?}", o.1)).collect();
        ids.sort();
        ids.dedup();
        assert_eq!(ids.len(), 5, "one thread an item");
        let again = each_on_a_thread(&items, |_| std::thread::current().id());
        assert_eq!(
            again[1..],
            out[1..].iter().map(|o| o.1).collect::<Vec<_>>()[..],
            "the same workers"
        );
        assert!(each_on_a_thread(&[] as &[u64], |&k| k).is_empty());
    }

    #[test]
    #[should_panic(expected = "share 3 failed")]
    fn a_panic_on_another_thread_reaches_the_caller() {
        each_on_a_thread(&[1, 2, 3], |&k| {
            if k == 3 {
                panic!("share {k} failed");
            }
            k
        });
    }
}
