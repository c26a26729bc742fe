"""Write the JSON Schemas (2020-12) of the typed models into docs/schemas/.

    python scripts/gen_schemas.py [--check]

``--check`` writes nothing and exits 1 if a file differs from what the code generates (CI runs
it through tests/test_schemas.py). The schemas are generated from the msgspec models, which are
the definition; a file here is never edited by hand.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "schemas"


def models() -> dict[str, Any]:
    """File stem -> typed model."""
    from planner.documents.plan_document import PlanDocument
    from planner.formats.tables import RequestTable, VehicleTable
    from runtime import wire

    return {"plan": PlanDocument, "request": RequestTable, "vehicle": VehicleTable, **{f"message.{name}": getattr(wire, name) for name in MESSAGES},
            "message.ErrorReply": wire._ErrorEnvelope}


MESSAGES = ("CellSetpoint", "ElbowSetpoints", "Arm", "Abort", "AbortLatch", "PlanStored", "AgentState", "MocapPose", "SimCommand", "SimReset", "SimResetReply",
            "GatewayStatus", "ElbowState")


def rendered() -> dict[str, str]:
    """File name -> its text."""
    from planner.typed import json_schema

    out = {}
    for stem, model in models().items():
        schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": f"atugv/{stem}.schema.json",
                  **json_schema(model)}
        out[f"{stem}.schema.json"] = json.dumps(schema, indent=2, sort_keys=True) + "\n"
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if docs/schemas/ differs from the code")
    args = ap.parse_args(argv)
    stale = []
    for name, text in rendered().items():
        path = OUT / name
        if args.check:
            if not path.exists() or path.read_text() != text:
                stale.append(name)
        else:
            from planner.atomic import write_bytes_atomic

            write_bytes_atomic(path, text.encode())
            print(path.relative_to(ROOT))
    if stale:
        print(f"docs/schemas/ out of date: {', '.join(stale)} (run python scripts/gen_schemas.py)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    raise SystemExit(main())
