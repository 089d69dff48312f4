//! The two faces of the service: REST (axum) and gRPC (tonic), one router on one port.

pub mod auth;
pub mod cosim;
pub mod dashboard;
pub mod edits;
pub mod error;
pub mod export;
pub mod extract;
pub mod figures;
pub mod grpc;
mod grpc_edits;
mod grpc_export;
mod metric_json;
pub mod rate_limit;
pub mod rest;
pub mod sampled_figures;
pub mod serve;
pub mod tls;
pub mod trace_body;

use std::convert::Infallible;

use axum::Router;
use axum::extract::Request;
use axum::response::IntoResponse;
use tonic::server::NamedService;
use tower::Service as TowerService;

use crate::pb;
use crate::service::Service;

/// The gRPC services: `rovlab.v1.Experiments`, health (`grpc.health.v1.Health`) and reflection.
pub struct GrpcServices {
    pub router: Router,
    pub health: tonic_health::server::HealthReporter,
}

fn route_grpc<S>(router: Router, service: S) -> Router
where
    S: TowerService<Request, Error = Infallible> + NamedService + Clone + Send + Sync + 'static,
    S::Response: IntoResponse,
    S::Future: Send + 'static,
{
    router.route_service(&format!("/{}/{{*rest}}", S::NAME), service)
}

/// gRPC routes without a fallback, so they merge with the REST router (whose fallback answers
/// unknown paths with a problem+json 404).
pub async fn grpc_services(service: Service) -> anyhow::Result<GrpcServices> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<pb::experiments_server::ExperimentsServer<grpc::GrpcApi>>()
        .await;
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let mut router = Router::new();
    router = route_grpc(router, cosim::CosimApi::server(service.clone()));
    router = route_grpc(router, grpc::GrpcApi::server(service));
    router = route_grpc(router, health_service);
    router = route_grpc(router, reflection().build_v1()?);
    router = route_grpc(router, reflection().build_v1alpha()?);
    Ok(GrpcServices { router, health })
}
