//! [`Workers`]: independent jobs (a run's trainings) side by side, each worker with a rayon
//! pool of its own.
//!
//! `w` workers split the machine's `n` cores, `max(1, n / w)` threads each; a worker takes
//! the next job in the order given as soon as its last one ends, and runs it inside its own
//! pool, so whatever the job parallelises (a training step's shards, a product's blocks)
//! stays on that worker's threads and never waits on another job's work.
//!
//! Why on a CPU: a sharded training step joins its shards every step and steps the optimiser
//! on one thread while the others wait; two trainings on a thread each keep both cores busy
//! without those joins (docs/performance.md, "Trainings side by side"). A job's numbers do
//! not depend on the threads it gets: the shards of a step are summed in their order, and
//! every parallel kernel splits its work the same way on any number of threads.

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use anyhow::{Context, Result};

/// How many jobs run at once, and on how many threads each.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Workers {
    /// Jobs at once.
    pub workers: usize,
    /// Threads of each worker's pool.
    pub threads: usize,
}

impl Workers {
    /// `workers` jobs at once (at least one, at most `jobs`) on `cores` cores.
    pub fn new(workers: usize, jobs: usize, cores: usize) -> Self {
        let workers = workers.clamp(1, jobs.max(1));
        Self {
            workers,
            threads: (cores / workers).max(1),
        }
    }

    /// Runs `job(i)` for every `i` in `0..count`, started in that order, and returns the
    /// results in that order. After a job fails no other starts; the first error (in job
    /// order) is returned once the jobs under way have ended.
    pub fn run<T: Send>(
        &self,
        count: usize,
        job: impl Fn(usize) -> Result<T> + Sync,
    ) -> Result<Vec<T>> {
        let next = AtomicUsize::new(0);
        let failed = AtomicBool::new(false);
        let results: Vec<Mutex<Option<Result<T>>>> = (0..count).map(|_| Mutex::new(None)).collect();
        let pools = (0..self.workers.min(count))
            .map(|w| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(self.threads)
                    .thread_name(move |t| format!("worker-{w}-{t}"))
                    .build()
                    .context("starting a worker's thread pool")
            })
            .collect::<Result<Vec<_>>>()?;
        // A panic in a job ends the scope with that panic, as it would without workers.
        std::thread::scope(|scope| {
            for pool in &pools {
                let (next, failed, results, job) = (&next, &failed, &results, &job);
                scope.spawn(move || {
                    pool.install(|| {
                        while !failed.load(Ordering::SeqCst) {
                            let i = next.fetch_add(1, Ordering::SeqCst);
                            if i >= count {
                                break;
                            }
                            let outcome = job(i);
                            if outcome.is_err() {
                                failed.store(true, Ordering::SeqCst);
                            }
                            *results[i].lock().expect("no job panicked holding it") = Some(outcome);
                        }
                    })
                });
            }
        });
        let mut done = Vec::with_capacity(count);
        let mut first_error = None;
        for slot in results {
            match slot.into_inner().expect("no job panicked holding it") {
                Some(Ok(value)) => done.push(value),
                Some(Err(err)) => {
                    first_error.get_or_insert(err);
                }
                // Not started: a job before it failed.
                None => {}
            }
        }
        match first_error {
            Some(err) => Err(err),
            None => Ok(done),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn workers_split_the_cores_and_never_outnumber_the_jobs() {
        // (asked for, jobs, cores) -> (workers, threads each)
        for ((asked, jobs, cores), expected) in [
            ((2, 20, 2), (2, 1)),
            ((1, 20, 2), (1, 2)),
            ((4, 2, 16), (2, 8)),
            ((3, 20, 2), (3, 1)),
            ((0, 0, 2), (1, 2)),
        ] {
            let got = Workers::new(asked, jobs, cores);
            assert_eq!(
                (got.workers, got.threads),
                expected,
                "{asked}, {jobs}, {cores}"
            );
        }
    }

    #[test]
    fn every_job_runs_once_on_a_pool_of_the_workers_threads_and_results_keep_their_order() {
        let workers = Workers::new(2, 7, 4);
        let results = workers
            .run(7, |i| Ok((i * i, rayon::current_num_threads())))
            .unwrap();
        let squares: Vec<usize> = results.iter().map(|r| r.0).collect();
        assert_eq!(squares, vec![0, 1, 4, 9, 16, 25, 36]);
        assert!(results.iter().all(|r| r.1 == 2), "{results:?}");
    }

    #[test]
    fn a_failed_job_stops_the_rest_and_its_error_comes_back() {
        let started = AtomicUsize::new(0);
        // One worker: the jobs run in order, so none after the failure starts.
        let err = Workers::new(1, 10, 2)
            .run(10, |i| {
                started.fetch_add(1, Ordering::SeqCst);
                if i == 3 {
                    anyhow::bail!("job {i} failed")
                }
                Ok(i)
            })
            .unwrap_err();
        assert_eq!(err.to_string(), "job 3 failed");
        assert_eq!(started.load(Ordering::SeqCst), 4);
    }
}
