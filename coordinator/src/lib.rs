//! The coordinator: REST API, scheduler, store. Not yet written: see issue 3.
