//! OIP v2 over gRPC: `inference.GRPCInferenceService` (ServerLive, ServerReady, ModelReady,
//! ServerMetadata, ModelMetadata, ModelInfer, and Triton's ModelConfig, RepositoryIndex,
//! RepositoryModelLoad, RepositoryModelUnload). BYTES and FP32 tensors travel as raw
//! contents (as tritonclient sends and expects them); typed `bytes_contents` input is
//! accepted too. Errors map through `api::edge::grpc::status_of`.

use std::sync::Arc;

use bytes::Bytes;
use tonic::{Request, Response, Status};

use super::Param;
use crate::api::auth::PriorityCeiling;
use crate::api::edge::grpc::{client_budget, status_of};
use crate::api::state::AppState;
use crate::engine::budget::Reservation;
use crate::error::SeaError;
use crate::imaging::ImageInput;
use crate::repository::VersionPolicy;

/// Code generated from proto/inference/grpc_predict_v2.proto.
#[allow(clippy::all)]
pub mod pb {
    tonic::include_proto!("inference");
}

use pb::infer_parameter::ParameterChoice;

/// The OIP gRPC service over the shared state.
pub struct InferenceService {
    state: Arc<AppState>,
}

impl InferenceService {
    pub fn new(state: Arc<AppState>) -> Self {
        InferenceService { state }
    }
}

fn param(p: &pb::InferParameter) -> Param {
    match &p.parameter_choice {
        Some(ParameterChoice::BoolParam(b)) => Param::Bool(*b),
        Some(ParameterChoice::Int64Param(i)) => Param::Int(*i),
        Some(ParameterChoice::Uint64Param(u)) => Param::Int(i64::try_from(*u).unwrap_or(i64::MAX)),
        Some(ParameterChoice::DoubleParam(d)) => Param::Float(*d),
        Some(ParameterChoice::StringParam(s)) => Param::Str(s.clone()),
        None => Param::Str(String::new()),
    }
}

fn images_of(r: &mut pb::ModelInferRequest) -> Result<Vec<ImageInput>, SeaError> {
    let [input] = r.inputs.as_slice() else {
        return Err(SeaError::BadRequest(format!(
            "the model takes exactly one input, \"image\"; the request has {}",
            r.inputs.len()
        )));
    };
    if input.datatype == "UINT8" {
        let data = match (r.raw_input_contents.pop(), &input.contents) {
            (Some(raw), _) => Bytes::from(raw),
            (None, Some(c)) => c
                .uint_contents
                .iter()
                .map(|&v| {
                    u8::try_from(v).map_err(|_| {
                        SeaError::BadRequest(format!("UINT8 value {v} is not in 0..=255"))
                    })
                })
                .collect::<Result<Vec<u8>, _>>()?
                .into(),
            (None, None) => {
                return Err(SeaError::BadRequest(
                    "input \"image\" carries no data".into(),
                ));
            }
        };
        return super::raw_frames(&input.name, &input.shape, data);
    }
    let images = match (r.raw_input_contents.pop(), &input.contents) {
        (Some(raw), _) => super::split_elements(&Bytes::from(raw))?,
        (None, Some(c)) => c
            .bytes_contents
            .iter()
            .map(|b| Bytes::from(b.clone()))
            .collect(),
        (None, None) => {
            return Err(SeaError::BadRequest(
                "input \"image\" carries no data".into(),
            ));
        }
    };
    super::check_input(&input.name, &input.datatype, &input.shape, images.len())?;
    Ok(images.into_iter().map(ImageInput::from).collect())
}

impl InferenceService {
    async fn run_infer(
        &self,
        request: Request<pb::ModelInferRequest>,
    ) -> Result<(pb::ModelInferResponse, Reservation), SeaError> {
        let budget = client_budget(request.metadata());
        let ceiling = request.extensions().get::<PriorityCeiling>().map(|c| c.0);
        let mut r = request.into_inner();
        let engine = self.state.engine(&r.model_name, &r.model_version)?;
        if r.raw_input_contents.len() > 1 {
            return Err(SeaError::BadRequest(
                "raw_input_contents has more entries than inputs".into(),
            ));
        }
        let images = images_of(&mut r)?;
        let params = super::options(r.parameters.iter().map(|(k, v)| (k.as_str(), param(v))))?;
        let names: Vec<String> = r.outputs.iter().map(|o| o.name.clone()).collect();
        let wanted = super::wanted_outputs(&names, &params.options)?;
        let mut options = params.options;
        options.priority = options.priority.capped(ceiling);
        let deadline = engine.deadline(
            budget.or(params.timeout),
            crate::telemetry::request::arrived(),
            options.priority,
        );
        let (outputs, reservation) =
            super::infer(&engine, images, options, deadline, &wanted).await?;
        let m = engine.info();
        let mut resp = pb::ModelInferResponse {
            model_name: m.name.clone(),
            model_version: m.version.clone(),
            id: r.id,
            ..Default::default()
        };
        for o in outputs {
            resp.raw_output_contents.push(o.data.raw());
            resp.outputs
                .push(pb::model_infer_response::InferOutputTensor {
                    name: o.name.into(),
                    datatype: o.datatype.into(),
                    shape: o.shape,
                    ..Default::default()
                });
        }
        Ok((resp, reservation))
    }
}

#[tonic::async_trait]
impl pb::grpc_inference_service_server::GrpcInferenceService for InferenceService {
    async fn server_live(
        &self,
        _: Request<pb::ServerLiveRequest>,
    ) -> Result<Response<pb::ServerLiveResponse>, Status> {
        Ok(Response::new(pb::ServerLiveResponse { live: true }))
    }

    async fn server_ready(
        &self,
        _: Request<pb::ServerReadyRequest>,
    ) -> Result<Response<pb::ServerReadyResponse>, Status> {
        Ok(Response::new(pb::ServerReadyResponse {
            ready: self.state.is_ready(),
        }))
    }

    async fn model_ready(
        &self,
        r: Request<pb::ModelReadyRequest>,
    ) -> Result<Response<pb::ModelReadyResponse>, Status> {
        let r = r.into_inner();
        let ready = self.state.is_model_ready(&r.name, &r.version);
        Ok(Response::new(pb::ModelReadyResponse { ready }))
    }

    async fn server_metadata(
        &self,
        _: Request<pb::ServerMetadataRequest>,
    ) -> Result<Response<pb::ServerMetadataResponse>, Status> {
        Ok(Response::new(pb::ServerMetadataResponse {
            name: crate::api::native::SERVER_NAME.into(),
            version: crate::api::native::SERVER_VERSION.into(),
            extensions: super::EXTENSIONS.iter().map(|e| e.to_string()).collect(),
        }))
    }

    async fn model_metadata(
        &self,
        r: Request<pb::ModelMetadataRequest>,
    ) -> Result<Response<pb::ModelMetadataResponse>, Status> {
        let r = r.into_inner();
        let m = self
            .state
            .model_info(&r.name, &r.version)
            .map_err(status_of)?;
        let tensors = |ts: Vec<super::TensorMeta>| {
            ts.into_iter()
                .map(|t| pb::model_metadata_response::TensorMetadata {
                    name: t.name.into(),
                    datatype: t.datatype.into(),
                    shape: t.shape,
                })
                .collect()
        };
        Ok(Response::new(pb::ModelMetadataResponse {
            name: m.name.clone(),
            versions: self.state.models.ready_versions(&m.name),
            platform: "sea-serve".into(),
            inputs: tensors(super::inputs()),
            outputs: tensors(super::outputs(&m)),
        }))
    }

    async fn model_infer(
        &self,
        r: Request<pb::ModelInferRequest>,
    ) -> Result<Response<pb::ModelInferResponse>, Status> {
        let (answer, reservation) = self.run_infer(r).await.map_err(status_of)?;
        let mut resp = Response::new(answer);
        resp.extensions_mut().insert(reservation);
        Ok(resp)
    }

    async fn model_config(
        &self,
        r: Request<pb::ModelConfigRequest>,
    ) -> Result<Response<pb::ModelConfigResponse>, Status> {
        let r = r.into_inner();
        let m = self
            .state
            .model_info(&r.name, &r.version)
            .map_err(status_of)?;
        let c = super::model_config(&m, self.state.models.version_policy(&m.name));
        Ok(Response::new(pb::ModelConfigResponse {
            config: Some(config(c)),
        }))
    }

    async fn repository_index(
        &self,
        r: Request<pb::RepositoryIndexRequest>,
    ) -> Result<Response<pb::RepositoryIndexResponse>, Status> {
        let models = self
            .state
            .models
            .index(r.into_inner().ready)
            .into_iter()
            .map(|e| pb::repository_index_response::ModelIndex {
                name: e.name,
                version: e.version,
                state: e.state,
                reason: e.reason,
            })
            .collect();
        Ok(Response::new(pb::RepositoryIndexResponse { models }))
    }

    async fn repository_model_load(
        &self,
        r: Request<pb::RepositoryModelLoadRequest>,
    ) -> Result<Response<pb::RepositoryModelLoadResponse>, Status> {
        self.control_here().map_err(status_of)?;
        let r = r.into_inner();
        super::check_load_parameters(r.parameters.keys().map(String::as_str)).map_err(status_of)?;
        let loaded = self.state.models.load(&r.model_name).await;
        self.state.changed();
        loaded.map_err(status_of)?;
        Ok(Response::new(pb::RepositoryModelLoadResponse {}))
    }

    async fn repository_model_unload(
        &self,
        r: Request<pb::RepositoryModelUnloadRequest>,
    ) -> Result<Response<pb::RepositoryModelUnloadResponse>, Status> {
        self.control_here().map_err(status_of)?;
        let unloaded = self.state.models.unload(&r.into_inner().model_name).await;
        self.state.changed();
        unloaded.map_err(status_of)?;
        Ok(Response::new(pb::RepositoryModelUnloadResponse {}))
    }
}

impl InferenceService {
    /// With a separate admin address, model control is served there only.
    fn control_here(&self) -> Result<(), SeaError> {
        if self.state.edge.admin_separate {
            return Err(SeaError::ModelControl(
                "model load and unload are served on the admin address (--admin-addr) only".into(),
            ));
        }
        Ok(())
    }
}

/// Triton's `ModelConfig` message of a model's configuration.
fn config(c: super::ModelConfigView) -> pb::ModelConfig {
    use pb::model_version_policy::{All, Latest, PolicyChoice, Specific};
    let data_type =
        |t: &str| pb::DataType::from_str_name(t).unwrap_or(pb::DataType::TypeInvalid) as i32;
    let policy = match c.version_policy {
        VersionPolicy::Latest { num_versions } => PolicyChoice::Latest(Latest {
            num_versions: num_versions as u32,
        }),
        VersionPolicy::All {} => PolicyChoice::All(All {}),
        VersionPolicy::Specific { versions } => PolicyChoice::Specific(Specific {
            versions: versions.into_iter().map(|v| v as i64).collect(),
        }),
    };
    let kind = pb::model_instance_group::Kind::from_str_name(c.kind)
        .unwrap_or(pb::model_instance_group::Kind::Auto);
    pb::ModelConfig {
        name: c.name.clone(),
        platform: "sea-serve".into(),
        backend: "sea-serve".into(),
        version_policy: Some(pb::ModelVersionPolicy {
            policy_choice: Some(policy),
        }),
        max_batch_size: c.max_batch_size as i32,
        input: c
            .inputs
            .iter()
            .map(|t| pb::ModelInput {
                name: t.name.into(),
                data_type: data_type(t.data_type),
                dims: t.dims.clone(),
            })
            .collect(),
        output: c
            .outputs
            .iter()
            .map(|t| pb::ModelOutput {
                name: t.name.into(),
                data_type: data_type(t.data_type),
                dims: t.dims.clone(),
            })
            .collect(),
        instance_group: vec![pb::ModelInstanceGroup {
            name: c.name,
            count: c.instances as i32,
            kind: kind as i32,
        }],
        dynamic_batching: Some(pb::ModelDynamicBatching {
            preferred_batch_size: vec![c.max_batch_size as i32],
            max_queue_delay_microseconds: c.max_queue_delay_us,
            priority_levels: c.priority_levels.into(),
            default_priority_level: c.default_priority.into(),
        }),
    }
}
