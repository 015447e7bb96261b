//! End-to-end tests that start real coordinators and workers live in `tests/tests/`.
