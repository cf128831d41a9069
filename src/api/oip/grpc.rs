//! OIP v2 over gRPC: `inference.GRPCInferenceService` (ServerLive, ServerReady, ModelReady,
//! ServerMetadata, ModelMetadata, ModelInfer). BYTES and FP32 tensors travel as raw
//! contents (as tritonclient sends and expects them); typed `bytes_contents` input is
//! accepted too. Errors map through `api::edge::grpc::status_of`.

use std::sync::Arc;

use bytes::Bytes;
use tonic::{Request, Response, Status};

use super::Param;
use crate::api::edge::grpc::{client_budget, status_of};
use crate::api::state::AppState;
use crate::error::SeaError;
use crate::imaging::ImageInput;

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
    ) -> Result<pb::ModelInferResponse, SeaError> {
        let budget = client_budget(request.metadata());
        let mut r = request.into_inner();
        let engine = self.state.engine()?;
        super::check_model(engine.info(), &r.model_name, &r.model_version)?;
        if r.raw_input_contents.len() > 1 {
            return Err(SeaError::BadRequest(
                "raw_input_contents has more entries than inputs".into(),
            ));
        }
        let images = images_of(&mut r)?;
        let params = super::options(r.parameters.iter().map(|(k, v)| (k.as_str(), param(v))))?;
        let names: Vec<String> = r.outputs.iter().map(|o| o.name.clone()).collect();
        let wanted = super::wanted_outputs(&names, &params.options)?;
        let deadline = engine.deadline(budget.or(params.timeout));
        let outputs = super::infer(&engine, images, params.options, deadline, &wanted).await?;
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
        Ok(resp)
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
        let ready = self.state.is_ready()
            && self
                .state
                .model_info()
                .is_ok_and(|m| m.answers_to(&r.name, &r.version));
        Ok(Response::new(pb::ModelReadyResponse { ready }))
    }

    async fn server_metadata(
        &self,
        _: Request<pb::ServerMetadataRequest>,
    ) -> Result<Response<pb::ServerMetadataResponse>, Status> {
        Ok(Response::new(pb::ServerMetadataResponse {
            name: "sea-serve".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            extensions: super::EXTENSIONS.iter().map(|e| e.to_string()).collect(),
        }))
    }

    async fn model_metadata(
        &self,
        r: Request<pb::ModelMetadataRequest>,
    ) -> Result<Response<pb::ModelMetadataResponse>, Status> {
        let r = r.into_inner();
        let m = self.state.model_info().map_err(status_of)?;
        super::check_model(&m, &r.name, &r.version).map_err(status_of)?;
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
            versions: vec![m.version.clone()],
            platform: "sea-serve".into(),
            inputs: tensors(super::inputs()),
            outputs: tensors(super::outputs(&m)),
        }))
    }

    async fn model_infer(
        &self,
        r: Request<pb::ModelInferRequest>,
    ) -> Result<Response<pb::ModelInferResponse>, Status> {
        self.run_infer(r)
            .await
            .map(Response::new)
            .map_err(status_of)
    }
}
