//! A minimal thread pool for embarrassingly parallel batches: scoped threads take the next item
//! index from a shared atomic counter and results are stored by index, so the output order — and
//! everything derived from it — does not depend on the thread count or on scheduling.

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use anyhow::{Result, anyhow};

/// The default worker count: every core the OS grants this process.
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Runs `job(i)` for every `i in 0..n` on up to `threads` threads and returns the results in
/// index order. The first error stops new items from being started (items already running
/// finish) and the error of the lowest failed index is returned, so a failing run reports the
/// same error whatever the scheduling was.
pub fn map_ordered<T, F>(n: usize, threads: usize, job: F) -> Result<Vec<T>>
where
    T: Send,
    F: Fn(usize) -> Result<T> + Sync,
{
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let slots: Mutex<Vec<Option<T>>> = Mutex::new((0..n).map(|_| None).collect());
    let errors: Mutex<Vec<(usize, anyhow::Error)>> = Mutex::new(Vec::new());
    let worker = || {
        loop {
            if failed.load(Ordering::Relaxed) {
                break;
            }
            let i = next.fetch_add(1, Ordering::Relaxed);
            if i >= n {
                break;
            }
            match job(i) {
                // A poisoned lock only means another worker panicked; the panic is re-raised
                // when the scope joins, so the data is never used in that case.
                Ok(v) => slots.lock().unwrap_or_else(|p| p.into_inner())[i] = Some(v),
                Err(e) => {
                    failed.store(true, Ordering::Relaxed);
                    errors.lock().unwrap_or_else(|p| p.into_inner()).push((i, e));
                }
            }
        }
    };
    std::thread::scope(|s| {
        for _ in 0..threads.clamp(1, n.max(1)) {
            s.spawn(worker);
        }
    });
    let mut errors = errors.into_inner().unwrap_or_else(|p| p.into_inner());
    errors.sort_by_key(|(i, _)| *i);
    if let Some((_, e)) = errors.into_iter().next() {
        return Err(e);
    }
    slots
        .into_inner()
        .unwrap_or_else(|p| p.into_inner())
        .into_iter()
        .collect::<Option<Vec<T>>>()
        .ok_or_else(|| anyhow!("internal error: a pool item produced no result"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_are_in_index_order_for_any_thread_count() {
        for threads in [1, 2, 5, 64] {
            let out = map_ordered(37, threads, |i| Ok(i * i)).unwrap();
            assert_eq!(out, (0..37).map(|i| i * i).collect::<Vec<_>>());
        }
        assert!(map_ordered(0, 4, Ok::<usize, anyhow::Error>).unwrap().is_empty());
    }

    #[test]
    fn the_lowest_failing_index_is_reported() {
        let e = map_ordered(10, 3, |i| if i % 4 == 3 { Err(anyhow!("item {i}")) } else { Ok(i) }).unwrap_err();
        assert_eq!(e.to_string(), "item 3");
    }
}
