//! The one way the update runs work on several threads: a share each.

/// `f` of every item, the first on this thread and each other on a thread
/// of its own, the results in the items' order. The threads live for this
/// call only: a minibatch's shares are few, and a spawn costs microseconds
/// against a share's milliseconds.
pub fn each_on_a_thread<I: Sync, T: Send>(items: &[I], f: impl Fn(&I) -> T + Sync) -> Vec<T> {
    let Some((first, others)) = items.split_first() else {
        return Vec::new();
    };
    let f = &f;
    std::thread::scope(|scope| {
        let others: Vec<_> = others.iter().map(|item| scope.spawn(move || f(item))).collect();
        let first = f(first);
        std::iter::once(first)
            .chain(
                others
                    .into_iter()
                    .map(|h| h.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic))),
            )
            .collect()
    })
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
