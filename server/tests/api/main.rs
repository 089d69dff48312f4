//! Integration tests of the whole server (one binary, so the workspace links once).

mod auth;
mod connections;
mod durability;
mod edits;
mod experiments;
mod export;
mod faults;
mod figures;
mod grpc;
mod health;
mod helpers;
mod hostile;
mod monte_carlo;
mod multinode;
mod nodes;
mod queries;
mod reads;
mod retention;
mod runs;
mod seeds;
mod series;
mod shared_store;
mod space;
mod tls;
mod trace_files;
mod validation;
