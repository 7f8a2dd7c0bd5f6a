"""Each service's `/docs` and `/redoc` work with no network: the pages load their scripts,
styles and icon from the service itself, never from another host (FastAPI's own pages
load Swagger UI from a CDN, and are blank offline)."""

import re
from collections.abc import AsyncIterator

import httpx
import pytest
from pydantic import SecretStr

from hypereyes_gateway.app import create_app as create_gateway
from hypereyes_gateway.settings import GatewaySettings
from hypereyes_harness.procs import SERVICE_TOKEN
from hypereyes_policy_sim.app import create_app as create_policy_sim
from hypereyes_policy_sim.settings import SimSettings
from tests import inproc

UNREACHABLE_REDIS = "redis://127.0.0.1:9/0"  # the pages need no Redis
_ASSET = re.compile(r"""(?:src|href)=["']([^"']+)["']|url: ?['"]([^'"]+)['"]""")


@pytest.fixture(params=["gateway", "policy-sim"])
async def http(request: pytest.FixtureRequest) -> AsyncIterator[httpx.AsyncClient]:
    if request.param == "gateway":
        settings = GatewaySettings(REDIS_URL=UNREACHABLE_REDIS, HYPEREYES_API_KEYS="0" * 64)
        app = create_gateway(settings)
    else:
        app = create_policy_sim(SimSettings(HYPEREYES_SERVICE_TOKEN=SecretStr(SERVICE_TOKEN)))
    async with inproc.serve(app) as client:
        yield client


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
async def test_the_api_reference_loads_everything_from_the_service_itself(
    http: httpx.AsyncClient, page: str
) -> None:
    answered = await http.get(page)
    assert answered.status_code == 200 and "text/html" in answered.headers["content-type"]
    found = [a or b for a, b in _ASSET.findall(answered.text)]
    assert found, answered.text
    assert [url for url in found if not url.startswith("/")] == []  # no other host
    for url in found:
        fetched = await http.get(url)
        assert fetched.status_code == 200, url
        assert len(fetched.content) > 1000 or url.endswith(".json"), url
