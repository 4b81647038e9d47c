pub mod clock;
pub mod planner;
pub mod profile;
pub mod retry;
pub mod shaper;
