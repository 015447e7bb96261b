//! What one import has spent of its [`ImportLimits`], charged while the
//! importers read, before the memory or work each charge stands for is
//! spent: node visits, triangles, texels and referenced bytes accumulate,
//! and a deadline (with an optional cancel flag a caller may raise) is
//! checked inside the importers' loops, so an import stops where it
//! crosses a bound instead of finishing a hostile file first.

use std::cell::{Cell, RefCell};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use super::ImportError;
use super::limits::{ImportLimits, Limit};

/// The running account of one import. Importers of one scene run on one
/// thread, so the counters are plain cells; only the cancel flag is shared.
#[derive(Debug)]
pub struct ImportBudget {
    /// The bounds being charged against.
    limits: ImportLimits,
    /// When the import must have ended (`None`: never, the limit being
    /// too far away to represent).
    deadline: Option<Instant>,
    /// Raised by whoever started the import (a request that timed out) to
    /// stop it at the next check.
    cancel: Option<Arc<AtomicBool>>,
    /// Node or prim visits so far ([`ImportLimits::max_nodes`]).
    nodes: Cell<u64>,
    /// Triangles emitted so far ([`ImportLimits::max_triangles`]).
    triangles: Cell<u64>,
    /// Texels decoded so far ([`ImportLimits::max_texels`]).
    texels: Cell<u64>,
    /// Referenced-file bytes read so far ([`ImportLimits::max_referenced_bytes`]).
    referenced: Cell<u64>,
    /// The first bound crossed, kept for readers whose callbacks cannot
    /// return our error (a USD layer that failed to open reads as "not
    /// found" to the USD reader): the import reports this instead.
    tripped: RefCell<Option<ImportError>>,
}

impl ImportBudget {
    /// A fresh account under `limits`; the clock starts now.
    pub fn new(limits: &ImportLimits) -> ImportBudget {
        ImportBudget {
            limits: *limits,
            deadline: Instant::now().checked_add(limits.max_import_time),
            cancel: None,
            nodes: Cell::new(0),
            triangles: Cell::new(0),
            texels: Cell::new(0),
            referenced: Cell::new(0),
            tripped: RefCell::new(None),
        }
    }

    /// The same budget, also stopped when `flag` is raised.
    pub fn cancelled_by(mut self, flag: Arc<AtomicBool>) -> ImportBudget {
        self.cancel = Some(flag);
        self
    }

    /// The limits this budget charges against.
    pub fn limits(&self) -> &ImportLimits {
        &self.limits
    }

    /// Records and returns the error for crossing `limit`.
    fn trip(&self, file: &str, limit: Limit, message: String) -> ImportError {
        let e = ImportError::Limit {
            file: file.to_string(),
            limit,
            message,
        };
        self.tripped.borrow_mut().get_or_insert_with(|| e.clone());
        e
    }

    /// Refuses the import for crossing `limit`, as `message` says.
    pub(crate) fn refuse(&self, file: &str, limit: Limit, message: String) -> ImportError {
        self.trip(file, limit, message)
    }

    /// The first bound this import crossed, if any.
    pub(crate) fn tripped(&self) -> Option<ImportError> {
        self.tripped.borrow().clone()
    }

    /// Errs once the deadline has passed or the import was cancelled.
    pub fn check_time(&self, file: &str) -> Result<(), ImportError> {
        if self
            .cancel
            .as_ref()
            .is_some_and(|c| c.load(Ordering::Relaxed))
        {
            return Err(self.trip(
                file,
                Limit::ImportTime,
                "the import was cancelled (its request timed out or went away)".into(),
            ));
        }
        if self.deadline.is_some_and(|d| Instant::now() >= d) {
            return Err(self.trip(
                file,
                Limit::ImportTime,
                format!(
                    "the import took longer than {:.1} s; simplify the scene or split it",
                    self.limits.max_import_time.as_secs_f64()
                ),
            ));
        }
        Ok(())
    }

    /// Adds `n` to `counter`, erring (without adding) past `max`.
    fn charge(
        &self,
        counter: &Cell<u64>,
        n: u64,
        max: u64,
        file: &str,
        limit: Limit,
        what: &str,
    ) -> Result<(), ImportError> {
        let total = counter.get().saturating_add(n);
        if total > max {
            return Err(self.trip(
                file,
                limit,
                format!("more than {max} {what} (at least {total})"),
            ));
        }
        counter.set(total);
        Ok(())
    }

    /// Charges `n` node or prim visits, and checks the clock (visits are
    /// what every hierarchy walk does in its loop).
    pub fn visit(&self, file: &str, n: u64) -> Result<(), ImportError> {
        self.check_time(file)?;
        let max = self.limits.max_nodes;
        self.charge(&self.nodes, n, max, file, Limit::Nodes, "node visits")
    }

    /// Charges `n` triangles, before they are built.
    pub fn triangles(&self, file: &str, n: u64) -> Result<(), ImportError> {
        let max = self.limits.max_triangles;
        self.charge(&self.triangles, n, max, file, Limit::Triangles, "triangles")
    }

    /// Charges `n` texels, before they are decoded.
    pub fn texels(&self, file: &str, n: u64) -> Result<(), ImportError> {
        let max = self.limits.max_texels;
        self.charge(&self.texels, n, max, file, Limit::Texels, "texels")
    }

    /// Charges `n` bytes of a referenced file, before they are copied.
    pub fn referenced(&self, file: &str, n: u64) -> Result<(), ImportError> {
        self.check_time(file)?;
        let max = self.limits.max_referenced_bytes;
        let what = "bytes of referenced files read";
        self.charge(&self.referenced, n, max, file, Limit::ReferencedBytes, what)
    }

    /// Errs when `depth` exceeds [`ImportLimits::max_depth`]; `what` names
    /// the nesting (in the error).
    pub fn depth(&self, file: &str, depth: usize, what: &str) -> Result<(), ImportError> {
        let max = self.limits.max_depth;
        if depth > max {
            return Err(self.trip(
                file,
                Limit::Depth,
                format!("{what} nested deeper than {max}"),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    fn limit_of(e: ImportError) -> Limit {
        match e {
            ImportError::Limit { limit, .. } => limit,
            e => panic!("not a limit: {e}"),
        }
    }

    #[test]
    fn each_counter_refuses_the_charge_that_crosses_its_limit_and_names_it() {
        let limits = ImportLimits {
            max_nodes: 3,
            max_triangles: 3,
            max_texels: 3,
            max_referenced_bytes: 3,
            ..ImportLimits::default()
        };
        let b = ImportBudget::new(&limits);
        b.visit("f", 3).unwrap();
        assert_eq!(limit_of(b.visit("f", 1).unwrap_err()), Limit::Nodes);
        b.triangles("f", 2).unwrap();
        assert_eq!(limit_of(b.triangles("f", 2).unwrap_err()), Limit::Triangles);
        b.triangles("f", 1).unwrap(); // a refused charge was not added
        assert_eq!(
            limit_of(b.texels("f", u64::MAX).unwrap_err()),
            Limit::Texels
        );
        assert_eq!(
            limit_of(b.referenced("f", 4).unwrap_err()),
            Limit::ReferencedBytes
        );
        // The first bound crossed is the one reported.
        assert_eq!(limit_of(b.tripped().unwrap()), Limit::Nodes);
    }

    #[test]
    fn a_passed_deadline_or_a_raised_cancel_flag_stops_the_next_check() {
        let over = ImportBudget::new(&ImportLimits {
            max_import_time: Duration::ZERO,
            ..ImportLimits::default()
        });
        let e = over.check_time("f").unwrap_err();
        assert!(e.to_string().contains("max_import_time"), "{e}");

        let flag = Arc::new(AtomicBool::new(false));
        let b = ImportBudget::new(&ImportLimits::default()).cancelled_by(flag.clone());
        b.check_time("f").unwrap();
        flag.store(true, Ordering::Relaxed);
        assert_eq!(limit_of(b.visit("f", 1).unwrap_err()), Limit::ImportTime);

        // No deadline at all for an already-checked scene.
        ImportBudget::new(&ImportLimits::already_checked())
            .check_time("f")
            .unwrap();
    }

    #[test]
    fn depth_is_refused_past_the_limit() {
        let b = ImportBudget::new(&ImportLimits {
            max_depth: 4,
            ..ImportLimits::default()
        });
        b.depth("f", 4, "nodes").unwrap();
        let e = b.depth("f", 5, "nodes").unwrap_err();
        assert!(e.to_string().contains("max_depth"), "{e}");
    }
}
