//! Integration tests of the whole server (one binary, so the workspace links once).

mod auth;
mod connections;
mod durability;
mod experiments;
mod export;
mod figures;
mod grpc;
mod health;
mod helpers;
mod hostile;
mod queries;
mod reads;
mod runs;
mod series;
mod validation;
