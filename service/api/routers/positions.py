"""``/v1/positions``: ingest one report or a batch; every valid report of a batch is stored."""

from __future__ import annotations

import json
import time
from collections import Counter
from typing import Any, Final

from fastapi import APIRouter, HTTPException, Request, status
from pydantic import TypeAdapter, ValidationError

from service.api.deps import MetricsDep, ResourcesDep, SettingsDep, StoreDep
from service.api.schemas import BatchResult, PositionAccepted, PositionReport, RejectedReport
from service.errors import InvalidReportError, StoreUnavailableError
from service.metrics import Metrics
from service.report_validation import Fix, clean_report

router = APIRouter(prefix="/v1/positions", tags=["positions"])

_REPORT: Final = TypeAdapter(PositionReport)
_REPORTS: Final = TypeAdapter(list[PositionReport])
#: Result label of reports rejected before they reach the store.
INVALID: Final = "invalid"


def validation_message(exc: ValidationError) -> str:
    """One line naming each bad field: ``lat: Input should be a valid number; ...``."""
    parts = []
    for err in exc.errors(include_url=False, include_input=False):
        loc = ".".join(str(x) for x in err["loc"]) or "report"
        parts.append(f"{loc}: {err['msg']}")
    return "; ".join(parts)


def to_fix(report: PositionReport, *, now_s: float, max_future_s: float) -> Fix:
    """Clean one parsed report (raises InvalidReportError with the reason)."""
    return clean_report(
        mmsi=report.mmsi,
        timestamp=report.timestamp,
        lat=report.lat,
        lon=report.lon,
        sog=report.sog,
        cog=report.cog,
        heading=report.heading,
        vessel_type=report.vessel_type,
        nav_status=report.nav_status,
        now_s=now_s,
        max_future_s=max_future_s,
    )


def _count_unavailable(metrics: Metrics, n: int) -> None:
    metrics.reports_ingested.labels("store_unavailable").inc(n)


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=PositionAccepted,
    responses={422: {"description": "The report is invalid; `detail` says why."}},
)
async def post_position(
    report: PositionReport, store: StoreDep, settings: SettingsDep, metrics: MetricsDep
) -> PositionAccepted:
    """Accept one position report into its vessel's window."""
    now_s = time.time()
    try:
        fix = to_fix(report, now_s=now_s, max_future_s=settings.max_future_s)
    except InvalidReportError as exc:
        metrics.reports_ingested.labels(INVALID).inc()
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from exc
    try:
        (outcome,) = await store.ingest([fix], now_s=now_s)
    except StoreUnavailableError:
        _count_unavailable(metrics, 1)
        raise
    metrics.reports_ingested.labels(outcome.result.value).inc()
    if not outcome.result.accepted:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, outcome.reason)
    return PositionAccepted(mmsi=fix.mmsi, result=outcome.result.value)


BATCH_BODY_SCHEMA: Final[dict[str, Any]] = {
    "type": "object",
    "required": ["reports"],
    "properties": {
        "reports": {
            "type": "array",
            "maxItems": 10_000,
            "items": {"$ref": "#/components/schemas/PositionReport"},
        }
    },
}


def _parse_batch(body: bytes, max_reports: int) -> list[Any]:
    try:
        data = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT, f"malformed JSON: {exc}"
        ) from exc
    if not isinstance(data, dict) or not isinstance(data.get("reports"), list):
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            'the body must be a JSON object {"reports": [...]}',
        )
    reports: list[Any] = data["reports"]
    if len(reports) > max_reports:
        raise HTTPException(
            status.HTTP_413_CONTENT_TOO_LARGE,
            f"a batch holds at most {max_reports} reports, got {len(reports)}",
        )
    return reports


@router.post(
    "/batch",
    response_model=BatchResult,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": BATCH_BODY_SCHEMA}},
        }
    },
    responses={
        413: {"description": "More reports than the batch limit, or a body over the size limit."},
        422: {"description": "The body is not JSON or not {'reports': [...]}."},
        503: {"description": "The store is down; nothing was stored. Retry after Retry-After."},
    },
)
async def post_batch(request: Request, store: StoreDep, resources: ResourcesDep) -> BatchResult:
    """Accept a batch of reports; each valid one is stored, each invalid one says why."""
    settings, metrics = resources.settings, resources.metrics
    raw = _parse_batch(await request.body(), settings.max_batch_reports)
    now_s = time.time()
    rejected: list[RejectedReport] = []
    parsed: list[tuple[int, PositionReport]] = []
    try:
        parsed = list(enumerate(_REPORTS.validate_python(raw)))
    except ValidationError:
        for i, item in enumerate(raw):
            try:
                parsed.append((i, _REPORT.validate_python(item)))
            except ValidationError as exc:
                rejected.append(RejectedReport(index=i, error=validation_message(exc)))
    fixes: list[Fix] = []
    where: list[int] = []
    for i, report in parsed:
        try:
            fixes.append(to_fix(report, now_s=now_s, max_future_s=settings.max_future_s))
            where.append(i)
        except InvalidReportError as exc:
            rejected.append(RejectedReport(index=i, error=str(exc)))
    try:
        outcomes = await store.ingest(fixes, now_s=now_s)
    except StoreUnavailableError:
        _count_unavailable(metrics, len(raw))
        raise
    counts: Counter[str] = Counter(o.result.value for o in outcomes)
    counts[INVALID] += len(rejected)
    accepted = 0
    for i, outcome in zip(where, outcomes, strict=True):
        if outcome.result.accepted:
            accepted += 1
        else:
            rejected.append(RejectedReport(index=i, error=outcome.reason or outcome.result.value))
    for result, n in counts.items():
        if n:
            metrics.reports_ingested.labels(result).inc(n)
    rejected.sort(key=lambda r: r.index)
    return BatchResult(accepted=accepted, rejected=rejected)
