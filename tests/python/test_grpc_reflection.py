"""gRPC reflection as Python's grpcio-reflection client sees it (it speaks the v1alpha
interface): every service is listed, and the affordance service's methods resolve."""

import grpc
from conftest import with_deadline
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase


def test_reflection_client_lists_and_resolves_services(sea_server):
    with grpc.insecure_channel(sea_server.grpc) as channel:
        db = ProtoReflectionDescriptorDatabase(with_deadline(channel))
        services = set(db.get_services())
        assert {"sea.v1.Affordance", "inference.GRPCInferenceService", "grpc.health.v1.Health"} <= services
        desc = db.FindFileContainingSymbol("sea.v1.Affordance")
        methods = {m.name for s in desc.service if s.name == "Affordance" for m in s.method}
        assert {"Predict", "PredictStream", "GetModel"} <= methods
