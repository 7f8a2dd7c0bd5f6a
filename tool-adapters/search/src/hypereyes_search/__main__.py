"""`python -m hypereyes_search [--host H] [--port P]`: run the search adapter."""

from hypereyes.serving import Service
from hypereyes_search.app import create_app
from hypereyes_search.backends.local import CorpusError
from hypereyes_search.settings import SearchSettings

if __name__ == "__main__":
    Service("hypereyes_search", SearchSettings, create_app, startup_errors=(CorpusError,)).serve()
