"""compose.yaml, short of Docker: it parses, its services are the layout the docs describe,
every setting it names exists and validates, every image command is one the image has, and
every secret and build argument it uses is defined. (The layout itself runs from the wheel in
tests/test_packaging.py.)"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import yaml

from service.settings import Settings
from tests.conftest import ROOT


def compose() -> dict:
    return yaml.safe_load((ROOT / "compose.yaml").read_text())


def test_the_layout_postgres_two_replicas_and_a_ray_cluster():
    spec = compose()
    services = spec["services"]
    assert set(services) == {"postgres", "densitrack", "ray-head", "ray-worker"}
    assert services["densitrack"]["deploy"]["replicas"] == 2
    for name, service in services.items():
        assert service.get("healthcheck") or name == "ray-worker", name  # a worker is its head's to watch
        for dependency in service.get("depends_on", {}):
            assert dependency in services
    assert services["densitrack"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    # every densitrack container is the one image, built with extras the wheel has
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    for name in ("densitrack", "ray-head", "ray-worker"):
        assert services[name]["image"] == "densitrack:latest"
        wanted = services[name]["build"]["args"]["EXTRAS"].split(",")
        assert set(wanted) <= set(extras) and {"postgres", "ray"} <= set(wanted)
    default = re.search(r"^ARG EXTRAS=(\S*)$", (ROOT / "Dockerfile").read_text(), re.M)
    assert default is not None and default.group(1) == services["densitrack"]["build"]["args"]["EXTRAS"]
    assert services["densitrack"]["command"][0] == "densitrack"
    assert services["ray-head"]["command"][:2] == ["ray", "start"] and "--head" in services["ray-head"]["command"]
    assert services["densitrack"]["healthcheck"]["test"] == ["CMD", "densitrack", "healthcheck"]


def test_every_setting_it_names_exists_and_validates():
    service = compose()["services"]["densitrack"]
    env = service["environment"]
    names = [k for k in env if k.startswith("DENSITRACK_")]
    fields = {f"DENSITRACK_{name.upper()}" for name in Settings.model_fields}
    assert names and set(names) <= fields, set(names) - fields
    settings = Settings(**{k.removeprefix("DENSITRACK_").lower(): v for k, v in env.items() if k in names})
    assert settings.jobs_url.startswith("postgresql://") and settings.executor == "ray"
    assert settings.ray_address.startswith("ray://ray-head:")
    # the secrets it reads are mounted into it and defined at the top
    secrets = compose()["secrets"]
    for path in (settings.jobs_password_file, settings.api_keys_file):
        assert str(path).startswith("/run/secrets/") and path.name in service["secrets"] and path.name in secrets
    postgres = compose()["services"]["postgres"]
    assert postgres["environment"]["POSTGRES_PASSWORD_FILE"] == str(settings.jobs_password_file)
    assert postgres["environment"]["POSTGRES_USER"] in settings.jobs_url
    # every node and every Ray client holds the cluster's token (token auth is Ray's default)
    for name in ("densitrack", "ray-head", "ray-worker"):
        spec = compose()["services"][name]
        token = Path(spec["environment"]["RAY_AUTH_TOKEN_PATH"])
        assert str(token).startswith("/run/secrets/") and token.name in spec["secrets"] and token.name in secrets
    # the Ray address the service joins is the head's client port
    port = re.search(r"--ray-client-server-port=(\d+)", " ".join(compose()["services"]["ray-head"]["command"]))
    assert port is not None and settings.ray_address.endswith(f":{port.group(1)}")
