//! The alerting HTTP service.
