"""The contract models and their generated artefacts (JSON Schema, field reference)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pydantic import BaseModel, ValidationError

from parts_cli.contract.models import Contract, Fallback, LabelsMode, Learner, Reset
from parts_cli.contract.reference import _models, contract_reference, contract_schema

ROOT = Path(__file__).resolve().parents[1]

MINIMAL = {
    "name": "tiny",
    "task": "lego_sort",
    "subtask": "grasp",
    "arm": "right",
    "entry": {"when": "gripper.opening > 0.8"},
    "action": {"mask": ["right.gripper"], "bounds": {"right.gripper": 0.5}},
    "success": {"postcondition": "wrist.brick_held"},
    "budget": {"max_steps": 90},
}


def test_minimal_contract_gets_the_documented_defaults() -> None:
    contract = Contract.model_validate(MINIMAL)
    assert contract.entry.frames == 3
    assert contract.action.clip == {} and contract.action.smoothing == 0.0
    assert contract.success.hold_s == 0.0 and contract.success.evidence.max_age_s == 0.25
    assert contract.reset == Reset() and contract.reset.fallback is Fallback.restage
    assert contract.evaluation.handoff == "base"
    assert contract.labels is LabelsMode.auto
    assert contract.learner == Learner() and contract.learner.reference_dropout == 0.3
    assert not contract.compose.recurs and contract.compose.requires == []


@pytest.mark.parametrize(
    ("section", "values"),
    [
        ("learner", {"reference_dropout": -0.1}),
        ("learner", {"tau": 1.5}),
        ("learner", {"batch_size": 0}),
        ("learner", {"learning_rate": 0}),
        ("learner", {"unknown": 1}),
        ("compose", {"alternatives": "Not Snake"}),
        ("evaluation", {"on_failure": "retry"}),
    ],
)
def test_out_of_range_values_are_rejected(section: str, values: dict) -> None:
    with pytest.raises(ValidationError) as caught:
        Contract.model_validate({**MINIMAL, section: values})
    assert caught.value.errors()[0]["loc"][0] == section


def test_every_field_of_every_model_has_a_docstring() -> None:
    for model in _models(Contract):
        assert model.__doc__, model
        for name, info in model.model_fields.items():
            assert info.description, f"{model.__name__}.{name} has no docstring"


def test_committed_schema_is_generated_from_the_models() -> None:
    committed = (ROOT / "schema" / "contract.schema.json").read_text()
    assert committed == contract_schema(), "run `parts contract schema`"
    schema = json.loads(committed)
    assert schema["additionalProperties"] is False
    assert set(schema["required"]) == {
        "name",
        "task",
        "subtask",
        "arm",
        "entry",
        "action",
        "success",
        "budget",
    }
    hold = schema["$defs"]["Success"]["properties"]["hold_s"]
    assert hold["minimum"] == 0.0 and "Persistence" in hold["description"]


def test_committed_reference_is_generated_from_the_docstrings() -> None:
    committed = (ROOT / "docs" / "contract-reference.md").read_text()
    assert committed == contract_reference(), "run `parts contract docs`"
    for model in _models(Contract):
        for name in model.model_fields:
            assert f"| `{name}` |" in committed
    assert "`restage`: Ask the backend to restage" in committed
    assert "at_entry(expr)" in committed  # the expression language is documented too


def test_models_forbid_extra_fields_everywhere() -> None:
    for model in _models(Contract):
        assert issubclass(model, BaseModel)
        assert model.model_config.get("extra") == "forbid", model
