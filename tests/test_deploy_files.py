"""Structure of Dockerfile, .dockerignore, docker-compose.yml and deploy/prometheus.yml.

No container engine runs here, so these tests parse the files and check what a reviewer would:
multi-stage slim Python 3.11 without torch, non-root, exec-form commands, a /healthz healthcheck,
the model inside, no secrets; compose services with healthchecks, ordered start-up and required
secrets from the environment; Prometheus scraping the API.
"""

from __future__ import annotations

import fnmatch
import json
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
SECRET_WORDS = re.compile(r"PASSWORD|SECRET|TOKEN|API_KEY|PRIVATE", re.IGNORECASE)


def dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) per instruction, continuation lines joined, comments dropped."""
    out: list[tuple[str, str]] = []
    buf = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


@pytest.fixture(scope="module")
def dockerfile() -> list[tuple[str, str]]:
    return dockerfile_instructions((ROOT / "Dockerfile").read_text())


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    return data


def _args(instructions: list[tuple[str, str]]) -> dict[str, str]:
    return {
        a.split("=", 1)[0]: a.split("=", 1)[1] for i, a in instructions if i == "ARG" and "=" in a
    }


def test_dockerfile_parser_on_a_known_case() -> None:
    got = dockerfile_instructions('# c\nFROM a AS b\nRUN x \\\n && y\n\nCMD ["p"]\n')
    assert got == [("FROM", "a AS b"), ("RUN", "x  && y"), ("CMD", '["p"]')]


def test_multi_stage_slim_python_311(dockerfile: list[tuple[str, str]]) -> None:
    args = _args(dockerfile)
    froms = [a for i, a in dockerfile if i == "FROM"]
    assert len(froms) >= 2, "multi-stage: a build stage and a runtime stage"
    images = [a.split()[0].replace("${PYTHON_IMAGE}", args.get("PYTHON_IMAGE", "")) for a in froms]
    assert all(re.fullmatch(r"python:3\.11-slim(-\w+)?", image) for image in images), images
    assert any(i == "COPY" and a.startswith("--from=build") for i, a in dockerfile)


def test_no_torch_and_base_dependencies_only(dockerfile: list[tuple[str, str]]) -> None:
    runs = " ".join(a for i, a in dockerfile if i == "RUN")
    assert "torch" not in runs.replace("find_spec('torch') is not None", "")
    assert "['project']['dependencies']" in runs, "installs pyproject's base dependencies"
    assert ".[" not in runs, "no extras (train/dev) in the image"
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert not [d for d in deps if d.lower().startswith("torch")]
    assert any(d.startswith("onnxruntime") for d in deps)


def test_runtime_is_non_root_with_exec_form_cmd_and_healthcheck(
    dockerfile: list[tuple[str, str]],
) -> None:
    last_from = max(n for n, (i, _) in enumerate(dockerfile) if i == "FROM")
    runtime = dockerfile[last_from:]
    users = [a for i, a in runtime if i == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0")
    names = [i for i, _ in runtime]
    assert names.index("USER") < names.index("CMD")
    (cmd,) = [json.loads(a) for i, a in runtime if i == "CMD"]
    assert cmd[:4] == ["python", "-m", "service.cli", "serve"] and "0.0.0.0" in cmd
    (health,) = [a for i, a in runtime if i == "HEALTHCHECK"]
    exec_form = json.loads(health[health.index("CMD") + 3 :].strip())
    assert isinstance(exec_form, list) and "/healthz" in " ".join(exec_form)
    assert any(i == "EXPOSE" and a == "8000" for i, a in runtime)


def test_image_contents_exist_and_are_not_ignored(dockerfile: list[tuple[str, str]]) -> None:
    patterns = [
        line.strip()
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    assert patterns[0] == "*", ".dockerignore is an allow-list"

    def included(rel: str) -> bool:
        keep = False
        for p in patterns:
            neg = p.startswith("!")
            pat = p[1:].rstrip("/") if neg else p.rstrip("/")
            if fnmatch.fnmatch(rel, pat) or rel.startswith(pat + "/"):
                keep = neg
        return keep

    sources = [a.split()[0] for i, a in dockerfile if i == "COPY" and not a.startswith("--from")]
    assert {"service/", "alembic/", "alembic.ini", "models/"} <= set(sources)
    for src in sources:
        assert (ROOT / src).exists(), f"COPY {src}: not in the repository" + (
            " (the image ships the committed model: vts export, then commit models/)"
            if src.startswith("models")
            else ""
        )
        assert included(src.rstrip("/")), f"COPY {src} is excluded by .dockerignore"
    assert (ROOT / "alembic" / "env.py").is_file()
    for secret_like in (".venv", "var", ".git", "tests", "training", ".env"):
        assert not included(secret_like), f"{secret_like} must stay out of the build context"


def test_no_secret_baked_in(dockerfile: list[tuple[str, str]]) -> None:
    for instr, args in dockerfile:
        if instr in ("ENV", "ARG", "LABEL"):
            assert not SECRET_WORDS.search(args), f"{instr} {args}"


def test_compose_services_and_start_order(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert {"api", "redis", "postgres", "prometheus"} <= set(services)
    for name, svc in services.items():
        assert "healthcheck" in svc and svc["healthcheck"]["test"], f"{name} has no healthcheck"
    api = services["api"]
    assert api["build"]["dockerfile"] == "Dockerfile"
    assert api["depends_on"] == {
        "redis": {"condition": "service_healthy"},
        "postgres": {"condition": "service_healthy"},
    }
    assert services["prometheus"]["depends_on"]["api"]["condition"] == "service_healthy"
    assert "/healthz" in " ".join(api["healthcheck"]["test"])
    env = api["environment"]
    assert env["VTS_REDIS_URL"].startswith("redis://") and "@redis:6379" in env["VTS_REDIS_URL"]
    assert env["VTS_DATABASE_URL"].startswith("postgresql+psycopg://")
    assert "@postgres:5432/" in env["VTS_DATABASE_URL"]
    for port in api["ports"] + services["prometheus"]["ports"]:
        assert str(port).startswith("127.0.0.1:"), "publish on loopback only"


def test_the_verifier_verifies_and_the_api_does_not(compose: dict[str, Any]) -> None:
    """`vts verify` beside the API on the same Redis and database, started once the API (which
    migrates the database) is healthy; the API itself does not verify; Prometheus scrapes the
    verifier's port."""
    services = compose["services"]
    api, verifier = services["api"], services["verifier"]
    assert verifier["image"] == api["image"]
    assert verifier["command"][:4] == ["python", "-m", "service.cli", "verify"]
    port = verifier["command"][verifier["command"].index("--metrics-port") + 1]
    assert "0.0.0.0" in verifier["command"]
    for name in ("VTS_REDIS_URL", "VTS_DATABASE_URL"):
        assert verifier["environment"][name] == api["environment"][name]
    assert api["environment"]["VTS_VERIFICATION_INTERVAL_S"] == "0"
    assert "VTS_VERIFICATION_INTERVAL_S" not in verifier["environment"]
    assert verifier["depends_on"] == {"api": {"condition": "service_healthy"}}
    assert f"127.0.0.1:{port}/metrics" in " ".join(verifier["healthcheck"]["test"])
    assert "ports" not in verifier, "nothing published: Prometheus scrapes it on the network"
    config = yaml.safe_load((ROOT / "deploy" / "prometheus.yml").read_text())
    targets = [
        t for job in config["scrape_configs"] for sc in job["static_configs"] for t in sc["targets"]
    ]
    assert f"verifier:{port}" in targets


def test_redis_is_append_only_with_a_volume(compose: dict[str, Any]) -> None:
    redis = compose["services"]["redis"]
    command = " ".join(redis["command"])
    assert "--appendonly yes" in command
    assert any(v.endswith(":/data") for v in redis["volumes"])
    assert "redis-data" in compose["volumes"]
    assert any(
        v.endswith(":/var/lib/postgresql/data") for v in compose["services"]["postgres"]["volumes"]
    )


def test_secrets_come_from_the_environment(compose: dict[str, Any]) -> None:
    text = (ROOT / "docker-compose.yml").read_text()
    required = set(re.findall(r"\$\{(\w+):\?", text))
    assert {"POSTGRES_PASSWORD", "REDIS_PASSWORD"} <= required

    def walk(node: Any, path: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                if SECRET_WORDS.search(str(k)) and isinstance(v, str):
                    assert re.fullmatch(r"\$\{\w+:\?[^}]*\}", v), f"{path}.{k} is not ${{VAR:?}}"
                walk(v, f"{path}.{k}")
        elif isinstance(node, list):
            for n, v in enumerate(node):
                walk(v, f"{path}[{n}]")
        elif isinstance(node, str):
            for user_pass in re.findall(r"://[^:/@\s]*:([^@\s]+)@", node):
                assert user_pass.startswith("${") and ":?" in user_pass, f"{path}: literal password"

    walk(compose, "compose")


def test_prometheus_scrapes_the_api(compose: dict[str, Any]) -> None:
    prom = compose["services"]["prometheus"]
    mounts = [v for v in prom["volumes"] if "prometheus.yml" in v]
    assert mounts and mounts[0].startswith("./deploy/prometheus.yml:")
    config = yaml.safe_load((ROOT / "deploy" / "prometheus.yml").read_text())
    jobs = {job["job_name"]: job for job in config["scrape_configs"]}
    api_jobs = [
        j
        for j in jobs.values()
        if any("api:8000" in t for sc in j["static_configs"] for t in sc["targets"])
    ]
    assert api_jobs and api_jobs[0].get("metrics_path", "/metrics") == "/metrics"


def test_alert_rules_are_mounted_and_name_metrics_the_app_exposes(
    compose: dict[str, Any], tmp_path: Path
) -> None:
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.config import Settings

    config = yaml.safe_load((ROOT / "deploy" / "prometheus.yml").read_text())
    (rule_file,) = config["rule_files"]
    mounts = {
        v.split(":")[1]: v.split(":")[0] for v in compose["services"]["prometheus"]["volumes"]
    }
    assert mounts[rule_file] == "./deploy/alerts.yml"
    rules = yaml.safe_load((ROOT / "deploy" / "alerts.yml").read_text())
    exprs = [r["expr"] for g in rules["groups"] for r in g["rules"]]
    assert all(
        r["alert"] and r["annotations"]["summary"] for g in rules["groups"] for r in g["rules"]
    )
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'vts.sqlite3'}")
    with TestClient(create_app(settings)) as client:
        exposed = client.get("/metrics").text
    names = {n for e in exprs for n in re.findall(r"\b(vts_[a-z_]+)", e)}
    assert names, "the rules watch the service's own metrics"
    for name in names:
        assert re.search(rf"^# TYPE {name.removesuffix('_bucket')}", exposed, re.M) or re.search(
            rf"^{name}\b", exposed, re.M
        ), f"alert uses {name}, which /metrics does not expose"


def test_service_runs_on_the_base_dependencies_only(tmp_path: Path) -> None:
    """What the image holds: the service starts (lifespan, migrations, key table) and its CLI
    parses with every train/dev-only package made unimportable."""
    import subprocess
    import sys

    blocked = ["torch", "polars", "pyarrow", "matplotlib", "scipy", "onnx", "training"]
    code = f"""
import asyncio, sys
for name in {blocked!r}:
    sys.modules[name] = None
from service.app import create_app
from service.cli import build_parser
from service.config import Settings
app = create_app(Settings(database_url="sqlite:///{tmp_path}/vts.sqlite3"))
async def main():
    async with app.router.lifespan_context(app):
        assert app.state.operations.database is not None
asyncio.run(main())
build_parser().parse_args(["keys", "list"])
print("ok")
"""
    run = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0 and run.stdout.strip().endswith("ok"), run.stderr[-2000:]


GRAFANA = ROOT / "deploy" / "grafana"


def test_grafana_is_provisioned_with_the_dashboard(compose: dict[str, Any]) -> None:
    grafana = compose["services"]["grafana"]
    assert grafana["depends_on"]["prometheus"]["condition"] == "service_healthy"
    assert all(str(p).startswith("127.0.0.1:") for p in grafana["ports"])
    mounts = dict(
        v.rsplit(":", 1)[0].split(":", 1) for v in grafana["volumes"] if v.endswith(":ro")
    )
    assert mounts["./deploy/grafana/provisioning"] == "/etc/grafana/provisioning"
    (source,) = yaml.safe_load((GRAFANA / "provisioning/datasources/prometheus.yml").read_text())[
        "datasources"
    ]
    assert source["type"] == "prometheus" and source["url"] == "http://prometheus:9090"
    (provider,) = yaml.safe_load((GRAFANA / "provisioning/dashboards/vts.yml").read_text())[
        "providers"
    ]
    host_dir = {inside: host for host, inside in mounts.items()}[provider["options"]["path"]]
    assert host_dir == "./deploy/grafana/dashboards"
    home = grafana["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert home.startswith(provider["options"]["path"] + "/")
    assert (ROOT / host_dir / Path(home).name).is_file()
    dashboard = json.loads((ROOT / host_dir / Path(home).name).read_text())
    uids = {p["datasource"]["uid"] for p in dashboard["panels"] if p["type"] != "row"} | {
        t["datasource"]["uid"] for p in dashboard["panels"] for t in p.get("targets", [])
    }
    assert uids == {source["uid"]}, "every panel queries the provisioned Prometheus"
    assert "grafana-data" in compose["volumes"]


def test_dashboard_shows_what_operators_watch_from_metrics_the_app_exposes(
    tmp_path: Path,
) -> None:
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.config import Settings

    dashboard = json.loads((GRAFANA / "dashboards" / "vts-forecast.json").read_text())
    panels = [p for p in dashboard["panels"] if p["type"] != "row"]
    titles = " ".join(p["title"].lower() for p in panels)
    for topic in ("ingested", "latency", "5xx", "constant velocity", "coverage"):
        assert topic in titles, f"no panel about {topic}"
    ids = [p["id"] for p in dashboard["panels"]]
    assert len(ids) == len(set(ids))
    exprs = [t["expr"] for p in panels for t in p["targets"]]
    # Model against constant velocity at every horizon, and coverage by horizon.
    for h in range(1, 5):
        assert any(f'horizon_h="{h}"' in e and "vts_forecast_error_km" in e for e in exprs)
    assert any(
        "vts_forecast_within_radius_total" in e and "vts_forecast_scored_total" in e for e in exprs
    )
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'vts.sqlite3'}")
    with TestClient(create_app(settings)) as client:
        exposed = client.get("/metrics").text
    types = set(re.findall(r"^# TYPE (vts_[a-z_]+)", exposed, re.M))
    for name in {n for e in exprs for n in re.findall(r"\b(vts_[a-z_]+)", e)}:
        base = re.sub(r"_(bucket|sum|count)$", "", name)
        assert name in types or base in types, f"the dashboard uses {name}, not on /metrics"
