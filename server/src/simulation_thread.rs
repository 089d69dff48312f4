//! A worker's simulation thread: one long-lived OS thread per worker, at a lowered priority, on
//! which the worker's simulations run one after another.
//!
//! Not a thread per run: a fresh thread starts with a cold stack, malloc arena, zstd context and
//! caches, and its first touches of them are page faults (~250 per run in `perf stat`). Not tokio's
//! blocking pool either: a pool thread keeps the nice value a simulation gives it (an unprivileged
//! thread cannot raise its priority again), so a submission resolved later on that thread would
//! wait behind the simulations. This thread only ever simulates, so its lowered priority is right
//! for everything it does.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::mpsc;

use tokio::sync::oneshot;
use tracing::warn;

/// One job: runs the work and sends its outcome.
type Job = Box<dyn FnOnce() + Send>;

/// How a job ended: its output, or the message of the panic that ended it.
pub type Outcome<T> = Result<T, String>;

/// The handle on a worker's simulation thread; the thread ends when the handle is dropped.
pub struct SimulationThread {
    /// `None` when no thread could be started: each job then gets a thread of its own.
    jobs: Option<mpsc::Sender<Job>>,
}

impl SimulationThread {
    /// Starts the thread (named `rovlab-simulation`) and lowers its priority.
    pub fn start() -> SimulationThread {
        let (jobs, queue) = mpsc::channel::<Job>();
        let started = std::thread::Builder::new()
            .name("rovlab-simulation".into())
            .spawn(move || {
                lower_thread_priority();
                for job in queue {
                    job();
                }
            });
        match started {
            Ok(_) => SimulationThread { jobs: Some(jobs) },
            Err(error) => {
                warn!(%error, "no simulation thread could be started; one per run instead");
                SimulationThread { jobs: None }
            }
        }
    }

    /// Runs `work` on the thread after the jobs before it; its output, or its panic's message (a
    /// panic does not end the thread).
    pub fn run<T, F>(&self, work: F) -> impl Future<Output = Outcome<T>> + use<T, F>
    where
        T: Send + 'static,
        F: FnOnce() -> T + Send + 'static,
    {
        let (sender, receiver) = oneshot::channel();
        let job: Job = Box::new(move || {
            let outcome = catch_unwind(AssertUnwindSafe(work))
                .map_err(|payload| panic_message(payload.as_ref()));
            let _ = sender.send(outcome);
        });
        // Should the thread be gone (it never is: jobs catch their panics), the job runs on a
        // thread of its own.
        let unsent = match &self.jobs {
            Some(jobs) => jobs.send(job).err().map(|mpsc::SendError(job)| job),
            None => Some(job),
        };
        async move {
            if let Some(job) = unsent {
                run_on_own_thread(job).await;
            }
            receiver
                .await
                .unwrap_or_else(|_| Err("the simulation thread ended without a result".into()))
        }
    }
}

/// Runs `job` on a new thread (lowered as the simulation thread is), or on the blocking pool
/// should no thread be available; returns once it has run.
async fn run_on_own_thread(job: Job) {
    let (done, finished) = oneshot::channel::<()>();
    let slot = std::sync::Arc::new(std::sync::Mutex::new(Some(job)));
    let on_thread = slot.clone();
    let take = |slot: &std::sync::Mutex<Option<Job>>| slot.lock().ok().and_then(|mut s| s.take());
    let spawned = std::thread::Builder::new()
        .name("rovlab-simulation".into())
        .spawn(move || {
            lower_thread_priority();
            if let Some(job) = take(&on_thread) {
                job();
            }
            let _ = done.send(());
        });
    match spawned {
        Ok(_) => {
            let _ = finished.await;
        }
        Err(error) => {
            warn!(%error, "no simulation thread could be started; simulating on the blocking pool");
            let _ = tokio::task::spawn_blocking(move || take(&slot).map(|job| job())).await;
        }
    }
}

pub(crate) fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// Simulations yield the CPU to the async runtime: with as many workers as cores, a submission
/// would otherwise wait for a time slice behind the simulations. On Linux the nice value is per
/// thread; elsewhere this does nothing.
pub(crate) fn lower_thread_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: plain system calls about the calling thread; no pointers are involved.
    unsafe {
        let thread = libc::gettid() as libc::id_t;
        if libc::getpriority(libc::PRIO_PROCESS, thread) < SIMULATION_NICE {
            libc::setpriority(libc::PRIO_PROCESS, thread, SIMULATION_NICE);
        }
    }
}

/// Nice value of simulation threads (0 is normal, 19 the lowest priority).
#[cfg(target_os = "linux")]
pub(crate) const SIMULATION_NICE: libc::c_int = 10;

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_os = "linux")]
    fn priority() -> libc::c_int {
        // SAFETY: a plain system call about the calling thread.
        unsafe { libc::getpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t) }
    }

    #[tokio::test]
    async fn jobs_run_in_turn_on_one_thread_and_a_panic_does_not_end_it() {
        let thread = SimulationThread::start();
        let first = thread.run(|| std::thread::current().id()).await.unwrap();
        let panicked = thread.run(|| -> u32 { panic!("the model blew up") }).await;
        assert_eq!(panicked, Err("the model blew up".to_string()));
        let after = thread.run(|| std::thread::current().id()).await.unwrap();
        assert_eq!(first, after, "the same thread, still alive after the panic");
        assert_ne!(first, std::thread::current().id());
        assert_eq!(thread.run(|| 6 * 7).await, Ok(42));
    }

    #[tokio::test]
    async fn without_a_thread_each_job_gets_one_of_its_own() {
        let thread = SimulationThread { jobs: None };
        let first = thread.run(|| std::thread::current().id()).await.unwrap();
        let second = thread.run(|| std::thread::current().id()).await.unwrap();
        assert_ne!(first, second);
        let panicked = thread.run(|| -> u32 { panic!("boom") }).await;
        assert_eq!(panicked, Err("boom".to_string()));
    }

    /// The simulation thread runs lowered; the blocking pool, where submissions are resolved,
    /// must stay at normal priority.
    #[cfg(target_os = "linux")]
    #[tokio::test]
    async fn the_simulation_thread_is_lowered_and_the_blocking_pool_is_not() {
        let normal = tokio::task::spawn_blocking(priority).await.unwrap();
        let thread = SimulationThread::start();
        for _ in 0..3 {
            assert_eq!(
                thread.run(priority).await.unwrap(),
                normal.max(SIMULATION_NICE)
            );
        }
        let fallback = SimulationThread { jobs: None };
        assert_eq!(
            fallback.run(priority).await.unwrap(),
            normal.max(SIMULATION_NICE)
        );
        for _ in 0..4 {
            assert_eq!(tokio::task::spawn_blocking(priority).await.unwrap(), normal);
        }
    }
}
