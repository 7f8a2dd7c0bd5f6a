"""What an app serves, read from its package's source: the route declarations, on the app
or on its routers, and the shared probes (`hypereyes.health`) where it installs them (for
the checks of the compose file and the Kubernetes manifests, which import no app)."""

import importlib.util
import re
from pathlib import Path


def serves(module: str, path: str) -> bool:
    """Whether the package of the app module `module` declares a GET route at `path` (or
    one of several methods, GET among them: `api_route`)."""
    spec = importlib.util.find_spec(module)
    assert spec is not None and spec.origin is not None
    route = re.compile(rf'@(app|router)\.(get|api_route)\("{re.escape(path)}"')
    sources = [source.read_text() for source in Path(spec.origin).parent.rglob("*.py")]
    if any("health.install(" in source for source in sources):
        probes = importlib.util.find_spec("hypereyes.health")
        assert probes is not None and probes.origin is not None
        sources.append(Path(probes.origin).read_text())
    return any(route.search(source) for source in sources)
