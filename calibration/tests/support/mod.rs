//! Helpers shared by the integration tests.

pub mod charuco_render;
