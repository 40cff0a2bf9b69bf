//! The thread pool every op runs in, and [`detached`], which runs an op there with the GIL
//! released.

use std::sync::{Arc, Mutex};

use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::error::Error;

/// The thread pool every op runs in.
///
/// rayon's global pool does not survive `fork()`: the child inherits a registry whose worker
/// threads do not exist, and its first parallel call waits forever (torch's DataLoader forks its
/// workers). So the ops run in a pool of ours, rebuilt whenever the process id changes.
///
/// Its size ([`pool_size`]): `RISKMM_NUM_THREADS` if set (> 0); else, inside a torch DataLoader
/// worker, the worker's share of its rank's cores, `max(1, share / num_workers)` (so N workers
/// together use the machine once instead of N times over); else the rank's `share`. `share` is
/// `max(1, cores / LOCAL_WORLD_SIZE)` (torchrun's ranks on this node; 1 rank when unset), and
/// `cores` is `RAYON_NUM_THREADS` if set, else the CPUs this process may run on.
pub(super) fn pool(py: Python<'_>) -> PyResult<Arc<rayon::ThreadPool>> {
    static POOL: Mutex<Option<(u32, Arc<rayon::ThreadPool>)>> = Mutex::new(None);
    let pid = std::process::id();
    let mut guard = POOL.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some((owner, pool)) = guard.as_ref() {
        if *owner == pid {
            return Ok(Arc::clone(pool));
        }
    }
    // In a forked child the inherited pool's threads are gone: leak it rather than drop it (a
    // drop would signal threads that do not exist).
    if let Some(stale) = guard.take() {
        std::mem::forget(stale);
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(pool_size(py))
        .thread_name(|i| format!("riskmm-{i}"))
        .build()
        .map_err(|e| Error::OutOfMemory(format!("cannot start the thread pool: {e}")))?;
    let pool = Arc::new(pool);
    *guard = Some((pid, Arc::clone(&pool)));
    Ok(pool)
}

/// A positive integer from the environment variable `name`, if set and valid.
fn env_threads(name: &str) -> Option<usize> {
    std::env::var(name)
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
        .filter(|&n| n > 0)
}

/// `num_workers` of the torch DataLoader worker this process is, if it is one. Asks torch only
/// if the process has already imported it (never imports it); any failure counts as "not a
/// worker".
fn dataloader_workers(py: Python<'_>) -> Option<usize> {
    let modules = py.import("sys").ok()?.getattr("modules").ok()?;
    let modules = modules.cast_into::<PyDict>().ok()?;
    let data = modules.get_item("torch.utils.data").ok()??;
    let info = data.getattr("get_worker_info").ok()?.call0().ok()?;
    if info.is_none() {
        return None;
    }
    info.getattr("num_workers").ok()?.extract::<usize>().ok()
}

/// The pool size of this process (see [`pool`]).
fn pool_size(py: Python<'_>) -> usize {
    if let Some(n) = env_threads("RISKMM_NUM_THREADS") {
        return n;
    }
    let cores = env_threads("RAYON_NUM_THREADS")
        .or_else(|| std::thread::available_parallelism().ok().map(|n| n.get()))
        .unwrap_or(1);
    // Under torchrun the node's cores are shared by LOCAL_WORLD_SIZE ranks.
    let ranks = env_threads("LOCAL_WORLD_SIZE").unwrap_or(1);
    let share = (cores / ranks).max(1);
    match dataloader_workers(py) {
        Some(w) if w > 0 => (share / w).max(1),
        _ => share,
    }
}

/// num_threads() -> the size of the ops' thread pool in this process (builds it if needed).
#[pyfunction]
fn num_threads(py: Python<'_>) -> PyResult<usize> {
    Ok(pool(py)?.current_num_threads())
}

/// Runs `f` with the GIL released, inside [`pool`], and maps its error to a Python exception.
pub(super) fn detached<T: Send>(
    py: Python<'_>,
    f: impl FnOnce() -> crate::Result<T> + Send,
) -> PyResult<T> {
    let pool = pool(py)?;
    Ok(py.detach(|| pool.install(f))?)
}

pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(num_threads, m)?)
}
