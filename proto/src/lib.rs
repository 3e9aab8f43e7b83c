//! The TopoNet wire contract: every message that crosses a process, the key
//! expression each travels on, and the one encode/decode pair per encoding.
//!
//! Public messages (robot inputs under `robot/<robot>/` and everything under
//! `semantic/<robot>/`) are JSON with Zenoh encoding `application/json`, so
//! any Zenoh client reads them without this crate. Internal messages (under
//! `toponet/`) are a versioned binary frame ([`codec`]); decoding both is
//! strict, and bad input is an error value, never a panic.
//!
//! # Layout
//!
//! - [`keys`]: validated [`Name`]s and one function per key expression.
//! - [`codec`]: [`encode`]/[`decode`] (binary, internal) and
//!   [`encode_json`]/[`decode_json`] (public), the protocol version, errors.
//! - [`robot_to_toponet`]: laser scans and poses a robot publishes.
//! - [`mapper_to_integrator`]: the topo-mapper's polar-grid query and its reply.
//! - [`mapper_to_services`]: graph deltas and snapshots.
//! - [`place_worker_to_aggregator`]: per-place class log-likelihoods.
//! - [`aggregator_to_template_worker`]: part batches and part results.
//! - [`toponet_to_clients`]: per-node semantics, novelty, graph, health.
//!
//! # Public keys and their JSON
//!
//! `robot/<robot>/scan` ([`ScanMessage`]; a range `>= range_max` is no
//! return, `null` an invalid beam):
//!
//! ```json
#![doc = include_str!("examples/scan.json")]
//! ```
//!
//! `robot/<robot>/pose` ([`PoseMessage`]):
//!
//! ```json
#![doc = include_str!("examples/pose.json")]
//! ```
//!
//! `semantic/<robot>/places/<id>` and `semantic/<robot>/placeholders/<id>`
//! ([`NodeSemantics`]; `local` is `null` for placeholders):
//!
//! ```json
#![doc = include_str!("examples/node_semantics.json")]
//! ```
//!
//! `semantic/<robot>/novelty` ([`Novelty`]):
//!
//! ```json
#![doc = include_str!("examples/novelty.json")]
//! ```
//!
//! `semantic/<robot>/graph` ([`GraphView`]):
//!
//! ```json
#![doc = include_str!("examples/graph.json")]
//! ```
//!
//! `semantic/<robot>/health/<service>` ([`Health`]):
//!
//! ```json
#![doc = include_str!("examples/health.json")]
//! ```
//!
//! A queryable answers `semantic/<robot>/**` from the latest state, so
//! `z_get -s 'semantic/r1/places/*'` works with no storage.
//!
//! # Internal keys
//!
//! | key | message | how |
//! |---|---|---|
//! | `toponet/<robot>/polar` | [`PolarRequest`] -> [`PolarReply`] | query |
//! | `toponet/<robot>/graph/delta` | [`GraphDelta`] | put |
//! | `toponet/<robot>/graph/snapshot` | [`GraphSnapshot`] | query |
//! | `toponet/<robot>/graph/history?from=<seq>` | [`GraphDelta`], one reply per delta from `seq` | query |
//! | `toponet/<robot>/graph/mapper/<epoch>` | (liveliness token: the topo-mapper is up) | |
//! | `toponet/<robot>/likelihood/<place>` | [`PlaceLikelihoods`] | put |
//! | `toponet/eval/<template>/<worker>` | [`PartBatch`] -> [`PartResults`] | query |
//! | `toponet/workers/<template>/<worker>` | (liveliness token) | |
//!
//! Deltas, snapshots and likelihoods name the graph they belong to
//! (`graph_epoch`): a topo-mapper that begins a new graph numbers its
//! deltas and node ids from 1 again, and consumers tell the graphs apart
//! by it ([`mapper_to_services`], "Which graph").
//!
//! Each frame is `[PROTOCOL_VERSION, kind, postcard body]`:
//!
//! ```
//! use toponet_proto::{PlaceLikelihoods, decode, encode};
//!
//! let m = PlaceLikelihoods::new(17, 0x5eed, 4, 12.5, vec![-3.0, -1.5]);
//! let bytes = encode(&m);
//! assert_eq!(bytes[0], toponet_proto::PROTOCOL_VERSION);
//! assert_eq!(decode::<PlaceLikelihoods>(&bytes), Ok(m));
//! let mut longer = bytes.clone();
//! longer.push(0);
//! assert!(decode::<PlaceLikelihoods>(&longer).is_err());
//! ```

#![deny(missing_docs)]

pub mod aggregator_to_template_worker;
pub mod codec;
pub mod keys;
pub mod mapper_to_integrator;
pub mod mapper_to_services;
pub mod place_worker_to_aggregator;
pub mod robot_to_toponet;
pub mod toponet_to_clients;

pub use aggregator_to_template_worker::{
    PartBatch, PartResults, RESULT_ABS_TOLERANCE, RESULT_EXACT_SPREAD, RESULT_REL_TOLERANCE,
    ResultsError,
};
pub use codec::{
    BINARY_ENCODING, DecodeError, Internal, JSON_ENCODING, MessageKind, PROTOCOL_VERSION, Public,
    decode, decode_json, encode, encode_json,
};
pub use keys::{InvalidName, Name};
pub use mapper_to_integrator::{
    MAX_VIEW_RADIUS, MAX_VIEWS, OccupancyPatch, POLAR_CELLS, PolarReply, PolarRequest,
};
pub use mapper_to_services::{Follow, GraphDelta, GraphSnapshot, NodeKind, NodeRecord, follow};
pub use place_worker_to_aggregator::{MAX_LOG_MAGNITUDE, PlaceLikelihoods};
pub use robot_to_toponet::{
    MAX_BEAMS, MAX_COORDINATE, MAX_POSE_BYTES, MAX_SCAN_BYTES, PoseMessage, ScanMessage,
};
pub use toponet_to_clients::{
    ClassDistribution, GraphNode, GraphView, Health, NodeSemantics, Novelty,
};
