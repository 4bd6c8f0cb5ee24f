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
//! without those joins (docs/notes/2026-12-18-performance-history.md, "Trainings side by side"). A job's numbers do
//! not depend on the threads it gets: the shards of a step are summed in their order, and
//! every parallel kernel splits its work the same way on any number of threads.

use std::sync::{Condvar, Mutex};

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

    /// Runs `job(i)` for every `i` in `0..after.len()`, started in that order except that job
    /// `i` starts only once job `after[i]` (when there is one) has ended: a free worker takes
    /// the first job in order whose prerequisite is done, and waits while there is none.
    /// Returns the results in job order. After a job fails no other starts; the first error
    /// (in job order) is returned once the jobs under way have ended.
    ///
    /// # Panics
    ///
    /// If a prerequisite does not come before its job (`after[i] >= i`).
    pub fn run_after<T: Send>(
        &self,
        after: &[Option<usize>],
        job: impl Fn(usize) -> Result<T> + Sync,
    ) -> Result<Vec<T>> {
        let count = after.len();
        for (i, &a) in after.iter().enumerate() {
            assert!(
                a.is_none_or(|a| a < i),
                "job {i} waits for job {a:?}, which does not come before it"
            );
        }
        let board = Mutex::new(Board {
            state: vec![JobState::Waiting; count],
            failed: false,
        });
        let changed = Condvar::new();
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
                let (board, changed, results, job) = (&board, &changed, &results, &job);
                scope.spawn(move || {
                    pool.install(|| {
                        while let Some(i) = board_next(board, changed, after) {
                            let outcome = job(i);
                            let failed = outcome.is_err();
                            *results[i].lock().expect("no job panicked holding it") = Some(outcome);
                            let mut b = board.lock().expect("no job panicked holding it");
                            b.state[i] = JobState::Done;
                            b.failed |= failed;
                            changed.notify_all();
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

/// Where each job of [`Workers::run_after`] stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum JobState {
    Waiting,
    Running,
    Done,
}

/// The jobs' states, and whether one failed.
struct Board {
    state: Vec<JobState>,
    failed: bool,
}

/// The next job a free worker takes (marked running): the first waiting one whose prerequisite
/// is done, waiting for one while others run; `None` when none is left or a job failed.
fn board_next(board: &Mutex<Board>, changed: &Condvar, after: &[Option<usize>]) -> Option<usize> {
    let mut b = board.lock().expect("no job panicked holding it");
    loop {
        if b.failed {
            return None;
        }
        let ready = (0..b.state.len()).find(|&i| {
            b.state[i] == JobState::Waiting && after[i].is_none_or(|a| b.state[a] == JobState::Done)
        });
        if let Some(i) = ready {
            b.state[i] = JobState::Running;
            return Some(i);
        }
        if !b.state.contains(&JobState::Waiting) {
            return None;
        }
        b = changed.wait(b).expect("no job panicked holding it");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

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
            .run_after(&[None; 7], |i| Ok((i * i, rayon::current_num_threads())))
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
            .run_after(&[None; 10], |i| {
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

    #[test]
    fn a_job_starts_only_after_its_prerequisite_has_ended() {
        // Jobs 2 and 3 wait for 0 and 1; job 1 does not end before job 4 has started, so a
        // worker that finds 3 not ready must take 4 rather than wait (else job 1 gives up after
        // its timeout and the test fails).
        let after = [None, None, Some(0), Some(1), None];
        let log = Mutex::new(Vec::new());
        let four_started = (Mutex::new(false), Condvar::new());
        let results = Workers::new(2, after.len(), 2)
            .run_after(&after, |i| {
                log.lock().unwrap().push(("start", i));
                if i == 4 {
                    *four_started.0.lock().unwrap() = true;
                    four_started.1.notify_all();
                }
                if i == 1 {
                    let started = four_started.0.lock().unwrap();
                    let (started, _) = four_started
                        .1
                        .wait_timeout_while(started, std::time::Duration::from_secs(30), |s| !*s)
                        .unwrap();
                    anyhow::ensure!(*started, "job 4 did not start while job 1 ran");
                }
                log.lock().unwrap().push(("end", i));
                Ok(i)
            })
            .unwrap();
        assert_eq!(results, vec![0, 1, 2, 3, 4]);
        let log = log.into_inner().unwrap();
        let at = |event: (&str, usize)| log.iter().position(|&e| e == event).unwrap();
        for (i, a) in after.iter().enumerate() {
            if let Some(a) = *a {
                assert!(at(("end", a)) < at(("start", i)), "{log:?}");
            }
        }
    }
}
