"""The report page: the result record rendered by the Jinja2 template ``report.html.j2``."""
from __future__ import annotations

import json
from pathlib import Path

TEMPLATE = "report.html.j2"


def html(result: dict, stability_note: str | None = None, player: str = "") -> str:
    """The HTML page of a report result (the dict written to report.json); ``stability_note``
    is shown under the stability table (where its rows came from when some are missing);
    ``player`` is the test motion's player fragment (``pipelines.player.player_html``)."""
    import jinja2
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(Path(__file__).parent), autoescape=True,
                             undefined=jinja2.StrictUndefined, keep_trailing_newline=True)
    env.filters["fmt"] = format                               # Python format specs: '.4g', 'g'
    env.filters["tojson_plain"] = json.dumps
    return env.get_template(TEMPLATE).render(r=result, stability_note=stability_note, player=player)
