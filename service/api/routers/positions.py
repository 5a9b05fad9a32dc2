"""``/v1/positions``: ingest one report or a batch; every valid report of a batch is stored."""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from typing import Any, Final

import orjson
from fastapi import APIRouter, HTTPException, Request, status
from pydantic import TypeAdapter, ValidationError

from service.api.deps import MetricsDep, ResourcesDep, SettingsDep, StoreDep
from service.api.schemas import BatchResult, PositionAccepted, PositionReport, RejectedReport
from service.config import Settings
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
    report: PositionReport,
    store: StoreDep,
    settings: SettingsDep,
    metrics: MetricsDep,
    resources: ResourcesDep,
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
    for listener in resources.report_listeners:
        listener({fix.mmsi: float(fix.t_s)})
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


def _lenient_json(body: bytes) -> Any:
    """The standard library's parse (it accepts NaN and Infinity, which the report rules then
    reject one report at a time), or 422 for a body that is not JSON."""
    try:
        return json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT, f"malformed JSON: {exc}"
        ) from exc


def _parse_batch(body: bytes, max_reports: int) -> list[Any]:
    try:
        data = orjson.loads(body)  # fast; strict JSON (no NaN / Infinity literals)
    except orjson.JSONDecodeError:
        data = _lenient_json(body)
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
    """Accept a batch of reports; each valid one is stored, each invalid one says why.

    The batch is validated in slices of ``ingest_slice_reports``, then stored in slices of
    about as many reports grouped by vessel (one store round trip each; a vessel's reports keep
    their batch order and vessels are independent, so the outcome is that of one pass).
    Between slices the event loop serves other requests, so a large batch never stalls
    forecasts.
    """
    settings, metrics = resources.settings, resources.metrics
    raw = _parse_batch(await request.body(), settings.max_batch_reports)
    now_s = time.time()
    rejected: list[RejectedReport] = []
    size = settings.ingest_slice_reports
    fixes: list[Fix] = []
    where: list[int] = []
    for lo in range(0, len(raw), size):
        if lo:
            await asyncio.sleep(0)
        _clean_slice(raw[lo : lo + size], lo, now_s, settings, rejected, fixes, where)
    counts: Counter[str] = Counter({INVALID: len(rejected)})
    accepted = 0
    applied = 0
    for part in _vessel_slices(fixes, size):
        if applied:
            await asyncio.sleep(0)  # the in-process store never yields on its own
        batch = [fixes[k] for k in part]
        try:
            outcomes = await store.ingest(batch, now_s=now_s)
        except StoreUnavailableError:
            if not applied:
                _count_unavailable(metrics, len(raw))
                raise  # nothing stored: the app's 503
            _count_unavailable(metrics, len(fixes) - applied)
            metrics.store_unavailable.inc()
            raise HTTPException(
                status.HTTP_503_SERVICE_UNAVAILABLE,
                f"the window store became unavailable after {applied} of {len(fixes)} valid "
                "reports were applied; sending the whole batch again is safe (reports already "
                "stored count as duplicates)",
                headers={"Retry-After": str(settings.retry_after_s)},
            ) from None
        applied += len(batch)
        if resources.report_listeners:
            latest: dict[int, float] = {}
            for f, o in zip(batch, outcomes, strict=True):
                if o.result.accepted and f.t_s > latest.get(f.mmsi, -math.inf):
                    latest[f.mmsi] = float(f.t_s)
            for listener in resources.report_listeners:
                listener(latest)
        for k, outcome in zip(part, outcomes, strict=True):
            counts[outcome.result.value] += 1
            if outcome.result.accepted:
                accepted += 1
            else:
                rejected.append(
                    RejectedReport(index=where[k], error=outcome.reason or outcome.result.value)
                )
    for result, n in counts.items():
        if n:
            metrics.reports_ingested.labels(result).inc(n)
    rejected.sort(key=lambda r: r.index)
    return BatchResult(accepted=accepted, rejected=rejected)


def _vessel_slices(fixes: Sequence[Fix], size: int) -> Iterator[list[int]]:
    """Indices of ``fixes`` in slices of about ``size``, grouped by vessel in order of first
    appearance, each vessel's fixes in their order (one spanning a cut continues in the next
    slice), so a store sees each vessel about once per batch, not once per slice."""
    by_vessel: dict[int, list[int]] = {}
    for k, fix in enumerate(fixes):
        by_vessel.setdefault(fix.mmsi, []).append(k)
    part: list[int] = []
    for idx in by_vessel.values():
        part.extend(idx)
        while len(part) >= size:
            yield part[:size]
            part = part[size:]
    if part:
        yield part


def _clean_slice(
    raw: list[Any],
    offset: int,
    now_s: float,
    settings: Settings,
    rejected: list[RejectedReport],
    fixes: list[Fix],
    where: list[int],
) -> None:
    """Append the fixes of the valid reports of one slice to ``fixes`` (their batch indices to
    ``where``) and the others to ``rejected`` with their reasons."""
    parsed: list[tuple[int, PositionReport]] = []
    try:
        parsed = list(enumerate(_REPORTS.validate_python(raw), offset))
    except ValidationError:
        for i, item in enumerate(raw, offset):
            try:
                parsed.append((i, _REPORT.validate_python(item)))
            except ValidationError as exc:
                rejected.append(RejectedReport(index=i, error=validation_message(exc)))
    for i, report in parsed:
        try:
            fixes.append(to_fix(report, now_s=now_s, max_future_s=settings.max_future_s))
            where.append(i)
        except InvalidReportError as exc:
            rejected.append(RejectedReport(index=i, error=str(exc)))
