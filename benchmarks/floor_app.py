"""The floor under the service benchmark: a bare FastAPI route answering a fixed forecast body.

``python -m uvicorn benchmarks.floor_app:app`` serves ``GET /v1/vessels/{mmsi}/forecast`` with
the same path and query validation as the service and a fixed body of the size of a real 4 h
forecast, so the same client and load show what FastAPI and uvicorn themselves cost.
"""

from __future__ import annotations

from typing import Annotated

import orjson
from fastapi import FastAPI, Path, Query, Response

BODY = orjson.dumps(
    {
        "mmsi": 367000001,
        "method": "cnn-ppo",
        "model_version": "cnn-ppo-20261213-ff74d420",
        "origin": {"timestamp": "2020-06-30T02:07:55Z", "lat": 40.6, "lon": -74.0},
        "points": [
            {
                "horizon_h": k,
                "timestamp": f"2020-06-30T0{2 + k}:07:55Z",
                "lat": 40.6 + 0.123456789 * k,
                "lon": -74.0 + 0.123456789 * k,
                "radius90_km": 3.21 * k,
            }
            for k in range(1, 5)
        ],
        "history_h": 10,
    }
)

app = FastAPI()


@app.get("/v1/vessels/{mmsi}/forecast")
async def forecast(
    mmsi: Annotated[int, Path(ge=100_000_000, le=999_999_999)],
    horizon_h: Annotated[int, Query(ge=1, le=4)] = 4,
) -> Response:
    """A fixed forecast-sized body."""
    return Response(BODY, media_type="application/json")
