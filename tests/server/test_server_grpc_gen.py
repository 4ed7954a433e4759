"""The committed gRPC code in protos/grpc_gen is what protos/generate.py makes of the proto today."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
GENERATED = ("planner_pb2.py", "planner_pb2.pyi", "planner_pb2_grpc.py")
# Lines that only record which grpcio-tools / protobuf version generated the code.
VERSION_LINES = re.compile(
    r"^(# Protobuf Python Version: .*|GRPC_GENERATED_VERSION = .*|_runtime_version\.ValidateProtobufRuntimeVersion\([^)]*\))$",
    re.MULTILINE,
)
RUNTIME_CHECK = re.compile(r"_runtime_version\.ValidateProtobufRuntimeVersion\(\s*[^)]*\)", re.DOTALL)


def _normalised(text: str) -> str:
    return VERSION_LINES.sub("<version>", RUNTIME_CHECK.sub("<version>", text))


@pytest.mark.unit
def test_committed_grpc_code_matches_the_proto(tmp_path):
    pytest.importorskip("grpc_tools", reason="grpcio-tools (the test extra) regenerates the stubs")
    subprocess.run([sys.executable, str(ROOT / "protos" / "generate.py"), "--out", str(tmp_path)], check=True, cwd=ROOT)
    for name in GENERATED:
        fresh = _normalised((tmp_path / name).read_text())
        committed = _normalised((ROOT / "protos" / "grpc_gen" / name).read_text())
        assert fresh == committed, f"protos/grpc_gen/{name} is stale: run protos/generate.sh and commit the result"


@pytest.mark.unit
def test_generated_stub_imports_inside_the_package():
    from protos.grpc_gen import planner_pb2, planner_pb2_grpc

    assert planner_pb2.DESCRIPTOR.name == "wmvae/v1/planner.proto"
    assert planner_pb2.DESCRIPTOR.package == "wmvae.v1"
    assert set(planner_pb2.DESCRIPTOR.services_by_name["Planner"].methods_by_name) == {"Plan", "Rollout", "Novelty", "Encode", "Models"}
    assert "import planner_pb2" not in (ROOT / "protos" / "grpc_gen" / "planner_pb2_grpc.py").read_text().replace("from . import planner_pb2", "")
    assert planner_pb2_grpc.PlannerStub.__module__ == "protos.grpc_gen.planner_pb2_grpc"


@pytest.mark.unit
def test_the_proto_and_the_openapi_document_state_the_defaults_the_engine_applies():
    from server import requests as req
    from server.schemas import PlanRequest

    proto = (ROOT / "protos" / "wmvae" / "v1" / "planner.proto").read_text()
    defaults = {"horizon": req.DEFAULT_HORIZON, "samples": req.DEFAULT_SAMPLES, "topk": req.DEFAULT_TOPK,
                "iterations": req.DEFAULT_ITERATIONS, "novelty_weight": req.DEFAULT_NOVELTY_WEIGHT, "seed": req.DEFAULT_SEED}
    for field_name, value in defaults.items():
        comment = re.search(rf"//([^\n]*)\n\s*optional \w+ {field_name} =", proto)
        assert comment and f"(default {value:g}" in comment.group(1), (field_name, comment and comment.group(1))
        assert f"(default {value:g})" in PlanRequest.model_fields[field_name].description, field_name


@pytest.mark.unit
def test_the_scalar_plan_options_are_named_alike_on_every_wire():
    """Each transport copies the scalar plan options by name: a field the JSON schema, the proto
    or the client's settings lacks (or spells differently) would be dropped silently."""
    from client.base import PlanSettings
    from protos.grpc_gen import planner_pb2
    from server.requests import PLAN_SCALAR_FIELDS
    from server.schemas import PlanRequest

    assert {"horizon", "samples", "novelty_weight", "planner", "novelty_scale", "deadline_s"} <= set(PLAN_SCALAR_FIELDS)
    proto_fields = planner_pb2.PlanRequest.DESCRIPTOR.fields_by_name
    for name in PLAN_SCALAR_FIELDS:
        assert name in PlanRequest.model_fields, name
        assert name in proto_fields, name
        field = proto_fields[name]
        repeated = field.is_repeated if hasattr(field, "is_repeated") else field.label == field.LABEL_REPEATED
        assert not repeated, name
        # Without presence, unset is the zero value: only names may be read so (a number's 0 is a value).
        assert field.has_presence or field.type == field.TYPE_STRING, name
    client_scalars = set(PlanSettings(horizon=3, samples=8, topk=2, iterations=1, seed=1, planner="cem", novelty_scale="raw").scalar_options())
    assert client_scalars <= set(PLAN_SCALAR_FIELDS), client_scalars - set(PLAN_SCALAR_FIELDS)


@pytest.mark.unit
def test_every_job_endpoint_is_served_on_both_wires_by_its_name():
    """A job endpoint is one entry of server.jobs.JOBS: the HTTP route, the JSON bodies and the
    gRPC method are found by its name, and the request dataclass names only fields the proto has."""
    import dataclasses

    from protos.grpc_gen import planner_pb2
    from server.grpc_service import job_operation
    from server.jobs import JOBS
    from server.schemas import JOB_ENDPOINTS

    assert set(JOB_ENDPOINTS) == set(JOBS) == {"rollout", "novelty", "encode"}
    methods = planner_pb2.DESCRIPTOR.services_by_name["Planner"].methods_by_name
    assert {job_operation(m) for m in methods} & set(JOBS) == set(JOBS)
    assert job_operation("SomeThing") == "some_thing" and job_operation("Rollout") == "rollout"
    for name, kind in JOBS.items():
        method = methods[name.capitalize()]
        proto_fields = set(method.input_type.fields_by_name) | set(method.input_type.oneofs_by_name)
        wanted = {f.name for f in dataclasses.fields(kind.input_type)} - {"received_at"}
        assert wanted <= proto_fields, (name, wanted - proto_fields)
        json_fields = set(JOB_ENDPOINTS[name][0].model_fields)
        assert {f for f in wanted if f != "start"} <= json_fields, (name, wanted - json_fields)
