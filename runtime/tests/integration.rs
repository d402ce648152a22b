//! Integration tests of the runtime (one binary). Each section is a module.
