//! The argmin observers: [`IterationLog`] records one [`IterationRecord`] per iteration,
//! [`ProgressObserver`] hands each one to a [`ProgressHook`] as it happens.

use super::*;

/// argmin observer that turns the solvers' KV into [`IterationRecord`]s. Clones share one
/// buffer: attach a clone with `ObserverMode::Always` and read the original afterwards.
#[derive(Clone, Debug, Default)]
pub struct IterationLog {
    inner: Rc<RefCell<LogData>>,
}

#[derive(Debug, Default)]
struct LogData {
    initial_residual_norm: Option<f64>,
    records: Vec<IterationRecord>,
}

impl IterationLog {
    /// An empty log.
    pub fn new() -> Self {
        Self::default()
    }

    /// Copies the records collected so far.
    pub fn records(&self) -> Vec<IterationRecord> {
        self.inner
            .try_borrow()
            .map(|d| d.records.clone())
            .unwrap_or_default()
    }

    /// Takes the records collected so far, leaving the log empty.
    pub fn take(&self) -> Vec<IterationRecord> {
        self.inner
            .try_borrow_mut()
            .map(|mut d| std::mem::take(&mut d.records))
            .unwrap_or_default()
    }

    /// `‖r(x₀)‖∞` as reported at initialisation, once the run has started.
    pub fn initial_residual_norm(&self) -> Option<f64> {
        self.inner
            .try_borrow()
            .ok()
            .and_then(|d| d.initial_residual_norm)
    }
}

fn kv_float(kv: &KV, key: &str) -> Option<f64> {
    kv.get(key).and_then(KvValue::get_float)
}

fn record_of<I: State>(state: &I, kv: &KV) -> IterationRecord {
    IterationRecord {
        iteration: state.get_iter() + 1,
        residual_norm: kv_float(kv, "residual_norm").unwrap_or(f64::NAN),
        step_length: kv_float(kv, "step_length").unwrap_or(f64::NAN),
        step_norm: kv_float(kv, "step_norm").unwrap_or(f64::NAN),
        damping: kv_float(kv, "damping"),
    }
}

/// argmin observer that passes every iteration's [`IterationRecord`] to a [`ProgressHook`]
/// as [`ProgressEvent::Iteration`] (the driver attaches one when
/// [`NonlinearOptions::progress`] is set).
#[derive(Clone, Debug)]
pub struct ProgressObserver {
    hook: ProgressHook,
}

impl ProgressObserver {
    /// An observer calling `hook`.
    pub fn new(hook: ProgressHook) -> Self {
        Self { hook }
    }
}

impl<I: State> Observe<I> for ProgressObserver {
    fn observe_iter(&mut self, state: &I, kv: &KV) -> Result<(), ArgminError> {
        self.hook
            .emit(&ProgressEvent::Iteration(record_of(state, kv)));
        Ok(())
    }
}

impl<I: State> Observe<I> for IterationLog {
    fn observe_init(&mut self, _name: &str, _state: &I, kv: &KV) -> Result<(), ArgminError> {
        self.inner
            .try_borrow_mut()
            .map_err(|_| ArgminError::from(internal("iteration log is borrowed")))?
            .initial_residual_norm = kv_float(kv, "residual_norm");
        Ok(())
    }

    fn observe_iter(&mut self, state: &I, kv: &KV) -> Result<(), ArgminError> {
        let record = record_of(state, kv);
        self.inner
            .try_borrow_mut()
            .map_err(|_| ArgminError::from(internal("iteration log is borrowed")))?
            .records
            .push(record);
        Ok(())
    }
}
