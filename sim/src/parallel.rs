//! The ordered parallel map that the project's determinism rests on: scene sets, scene
//! families and evaluations run their items on several threads, and the result is in item
//! order whatever the thread count and the scheduling, because each item depends on its
//! index alone (its seed is derived from it) and the results are put back in index order.

use std::sync::atomic::{AtomicUsize, Ordering};

/// `f(state, i)` for every `i` in `0..count` on `threads` threads (at least one), each
/// thread with its own `state` from `init`; the results in index order. Items are handed
/// out one at a time (long and short items balance). A panic in `f` is raised again here.
pub fn ordered_map<T, S>(
    count: usize,
    threads: usize,
    init: impl Fn() -> S + Sync,
    f: impl Fn(&mut S, usize) -> T + Sync,
) -> Vec<T>
where
    T: Send,
{
    let next = AtomicUsize::new(0);
    let mut out: Vec<(usize, T)> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads.clamp(1, count.max(1)))
            .map(|_| {
                scope.spawn(|| {
                    let mut state = init();
                    let mut done = Vec::new();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        if i >= count {
                            break done;
                        }
                        done.push((i, f(&mut state, i)));
                    }
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|w| w.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)))
            .collect()
    });
    out.sort_unstable_by_key(|(i, _)| *i);
    out.into_iter().map(|(_, t)| t).collect()
}

#[cfg(test)]
mod tests {
    use super::ordered_map;

    #[test]
    fn results_are_in_index_order_for_any_thread_count() {
        let one = ordered_map(
            1000,
            1,
            || 0u64,
            |calls, i| {
                *calls += 1;
                (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
            },
        );
        for threads in [2, 3, 8, 2000] {
            assert_eq!(
                ordered_map(1000, threads, || (), |_, i| (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)),
                one
            );
        }
        assert!(ordered_map(0, 4, || (), |_, i| i).is_empty());
        assert_eq!(ordered_map(3, 0, || (), |_, i| i), vec![0, 1, 2]);
    }
}
