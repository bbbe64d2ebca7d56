//! The app's one kind of background work: a thread that sends what it makes (items, progress, a
//! result) over a channel, can be cancelled, and wakes the UI on every report, so that the UI
//! never waits on a lock and a finished task is drawn without waiting for input. Tracking, the
//! frame server, NRSfM builds, refits and file dialogs all run as a [`Task`].

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{channel, Receiver, Sender, TryRecvError};
use std::sync::Arc;

/// What wakes the UI (its repaint request).
pub type Wake = Arc<dyn Fn() + Send + Sync>;

enum Report<T, R> {
    Item(T),
    Progress(f32, String),
    Done(R),
}

/// The worker's side of a task.
pub struct Reporter<T, R> {
    tx: Sender<Report<T, R>>,
    wake: Wake,
    cancel: Arc<AtomicBool>,
}

impl<T, R> Reporter<T, R> {
    /// Sends one item; false once the task's owner is gone (the worker should stop).
    pub fn item(&self, item: T) -> bool {
        let sent = self.tx.send(Report::Item(item)).is_ok();
        (self.wake)();
        sent
    }

    /// How far the work is (0..=1) and what it is doing.
    pub fn progress(&self, fraction: f32, stage: impl Into<String>) {
        let _ = self.tx.send(Report::Progress(fraction, stage.into()));
        (self.wake)();
    }

    /// Whether the owner asked the work to stop (or dropped the task).
    pub fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    /// The cancel flag itself, to hand to work in the core that checks one (NRSfM).
    pub fn cancel_flag(&self) -> Arc<AtomicBool> {
        self.cancel.clone()
    }
}

/// The UI's side of a task: take in its reports with [`Task::poll`] at the start of a frame.
pub struct Task<T, R> {
    rx: Receiver<Report<T, R>>,
    cancel: Arc<AtomicBool>,
    progress: Option<(f32, String)>,
    /// The work has ended (its result came, or its thread is gone).
    ended: bool,
    /// The result, or why there is none (the thread could not start, or stopped in a panic).
    result: Option<Result<R, String>>,
}

impl<T: Send + 'static, R: Send + 'static> Task<T, R> {
    /// Runs `work` on a thread named `name`; its return value is the task's result.
    pub fn spawn(
        name: &str,
        wake: Wake,
        work: impl FnOnce(&Reporter<T, R>) -> R + Send + 'static,
    ) -> Task<T, R> {
        let cancel = Arc::new(AtomicBool::new(false));
        let (tx, rx) = channel();
        let reporter = Reporter {
            tx,
            wake,
            cancel: cancel.clone(),
        };
        let spawned = std::thread::Builder::new()
            .name(format!("facetrace-{name}"))
            .spawn(move || {
                let r = work(&reporter);
                let _ = reporter.tx.send(Report::Done(r));
                (reporter.wake)();
            });
        let result = spawned
            .err()
            .map(|e| Err(format!("cannot start the {name} thread: {e}")));
        Task {
            rx,
            cancel,
            progress: None,
            ended: result.is_some(),
            result,
        }
    }
}

impl<T, R> Task<T, R> {
    /// Takes in every report sent since the last call; returns the items.
    pub fn poll(&mut self) -> Vec<T> {
        let mut items = Vec::new();
        while !self.ended {
            match self.rx.try_recv() {
                Ok(Report::Item(t)) => items.push(t),
                Ok(Report::Progress(f, s)) => self.progress = Some((f, s)),
                Ok(Report::Done(r)) => (self.ended, self.result) = (true, Some(Ok(r))),
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    self.ended = true;
                    self.result = Some(Err("the work stopped unexpectedly".into()));
                }
            }
        }
        items
    }

    /// The last progress report.
    pub fn progress(&self) -> Option<(f32, &str)> {
        self.progress.as_ref().map(|(f, s)| (*f, s.as_str()))
    }

    pub fn finished(&self) -> bool {
        self.ended
    }

    pub fn result(&self) -> Option<&Result<R, String>> {
        self.result.as_ref()
    }

    pub fn take_result(&mut self) -> Option<Result<R, String>> {
        self.result.take()
    }

    /// Asks the work to stop; its result still comes.
    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }
}

impl<T, R> Drop for Task<T, R> {
    fn drop(&mut self) {
        self.cancel();
    }
}
