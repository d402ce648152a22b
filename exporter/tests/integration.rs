//! Integration tests of the exporter (one binary). Each section is a module.
