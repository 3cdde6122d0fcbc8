"""`lens farm`: the farm's command-line client, over `lens_client` (HTTP only: no torch, no server code).

    lens farm submit scene kitchen.zip --wait
    lens farm submit pipeline --scene SCENE --lens-preset outdoor --ratio 5 --width 320 --height 240 --epochs 30
    lens farm wait JOB            # progress bars; exit 0 succeeded, 1 failed or cancelled, 124 timed out
    lens farm status [JOB]        # one job, or the newest jobs
    lens farm artifacts JOB 'plots/*'
    lens farm download JOB --out run/     # resumes NAME.part files
    lens farm cancel JOB
    lens farm compare REAL_ONLY_JOB LENS_JOB --out cmp/   # error_vs_ratio.png
    lens farm localize JOB frames/ photo.jpg --csv         # camera poses from the job's regressor
"""

from __future__ import annotations

import click

from lens_client.cli.compare import compare
from lens_client.cli.files import artifacts, download
from lens_client.cli.follow import cancel, scenes, status, wait
from lens_client.cli.localize import localize
from lens_client.cli.submit import submit


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def farm() -> None:
    """Drive a LENS farm over its HTTP API: submit scenes and jobs, follow them, fetch their outputs.

    Every command takes --url (or $LENS_API_URL), --api-key (or $LENS_API_KEY) and --json. The API itself
    documents every field at URL/docs (OpenAPI at URL/openapi.json); the dashboard is at URL/.

    \b
    lens farm submit scene kitchen.zip --wait
    lens farm submit pipeline --scene SCENE --lens-preset outdoor --ratio 5 \\
        --width 320 --height 240 --epochs 30 --wait
    lens farm status JOB
    lens farm download JOB 'plots/*' --out run/
    lens farm localize JOB frames/ --json
    """


for command in (submit, status, wait, cancel, artifacts, download, scenes, compare, localize):
    farm.add_command(command)
