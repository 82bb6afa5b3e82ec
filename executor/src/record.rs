//! Episode recording on the robot: the format itself (schemas, topics, the
//! writer and readers, episode metadata and labels) is `tacsushi-recording`,
//! re-exported here; [`live`] runs its writer on its own threads beside the
//! servo loop; [`audit`] checks a recording's command stream against the
//! guard's limits.

pub use tacsushi_recording::*;

pub mod audit;
pub mod live;
