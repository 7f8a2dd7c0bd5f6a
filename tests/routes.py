"""What an app serves, read from its package's source: the route declarations, on the app
or on its routers (for the checks of the compose file and the Kubernetes manifests, which
import no app)."""

import importlib.util
import re
from pathlib import Path


def serves(module: str, path: str) -> bool:
    """Whether the package of the app module `module` declares a GET route at `path` (or
    one of several methods, GET among them: `api_route`)."""
    spec = importlib.util.find_spec(module)
    assert spec is not None and spec.origin is not None
    route = re.compile(rf'@(app|router)\.(get|api_route)\("{re.escape(path)}"')
    package = Path(spec.origin).parent
    return any(route.search(source.read_text()) for source in package.rglob("*.py"))
