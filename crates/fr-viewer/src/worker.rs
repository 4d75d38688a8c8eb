//! One piece of long work (a registration, a refinement re-run) in a worker thread: the stage it
//! last reported through fr-core's progress callback, when it started, and its result once done.
//! A panic in the work is caught and becomes an error; the window never blocks on it.

use std::sync::mpsc::{Receiver, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// Long work running in a worker thread, yielding a `T` or an error message.
pub struct Worker<T> {
    /// When it started.
    pub started: Instant,
    /// The stage the work last reported (`alignment…`, `refine done`, …).
    stage: Arc<Mutex<String>>,
    rx: Receiver<Result<T, String>>,
    /// What the work is, in the messages (`registration`, `refinement`).
    what: &'static str,
}

impl<T: Send + 'static> Worker<T> {
    /// Runs `work` in a thread named `fr-viewer {what}`, handing it a progress callback (fr-core's
    /// `Progress` signature) that updates [`Worker::stage`]; `first_stage` is shown until the
    /// work reports.
    pub fn start<F>(what: &'static str, first_stage: &str, work: F) -> Result<Worker<T>, String>
    where
        F: FnOnce(fr_core::Progress) -> Result<T, String> + Send + 'static,
    {
        let stage = Arc::new(Mutex::new(first_stage.to_string()));
        let (tx, rx) = std::sync::mpsc::channel();
        let st = stage.clone();
        std::thread::Builder::new()
            .name(format!("fr-viewer {what}"))
            .spawn(move || {
                let progress = move |s: &str, done: u64, total: u64| {
                    if let Ok(mut g) = st.lock() {
                        *g = if done < total { format!("{s}…") } else { format!("{s} done") };
                    }
                };
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| work(&progress)));
                let _ = tx.send(r.unwrap_or_else(|_| Err(format!("the {what} panicked"))));
            })
            .map_err(|e| format!("cannot start the {what} thread: {e}"))?;
        Ok(Worker { started: Instant::now(), stage, rx, what })
    }
}

impl<T> Worker<T> {
    /// The result when finished (`None`: still running).
    pub fn try_result(&self) -> Option<Result<T, String>> {
        match self.rx.try_recv() {
            Ok(r) => Some(r),
            Err(TryRecvError::Empty) => None,
            Err(TryRecvError::Disconnected) => Some(Err(format!("the {} thread ended without a result", self.what))),
        }
    }

    /// The stage shown with the spinner.
    pub fn stage(&self) -> String {
        self.stage.lock().map(|s| s.clone()).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wait<T>(w: &Worker<T>) -> Result<T, String> {
        loop {
            if let Some(r) = w.try_result() {
                return r;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    }

    #[test]
    fn reports_the_stage_and_the_result() {
        let w = Worker::start("test", "starting", |progress| {
            progress("refine", 1, 3);
            Ok(7)
        })
        .unwrap();
        assert_eq!(wait(&w), Ok(7));
        assert_eq!(w.stage(), "refine…");
    }

    #[test]
    fn a_panic_becomes_an_error() {
        let w: Worker<()> = Worker::start("test", "starting", |_| panic!("boom")).unwrap();
        assert_eq!(wait(&w), Err("the test panicked".to_string()));
        assert_eq!(w.stage(), "starting");
    }
}
