"""The `lens` executable: one click group; each pipeline step registers its commands here."""

from __future__ import annotations

import click

from lens_core import __version__
from lens_core.cli.demo import demo
from lens_core.cli.localize import localize
from lens_core.cli.nerf import nerf
from lens_core.cli.pipeline import pipeline
from lens_core.cli.poses import poses
from lens_core.cli.regress import regress
from lens_core.cli.scene import scene


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="lens")
def main() -> None:
    """LENS farm: camera relocalization from a few posed images.

    Train a NeRF-W on a scene, place virtual cameras where the scene is empty, render
    them, and train a CoordiNet pose regressor on real plus synthetic views.
    """


main.add_command(demo)
main.add_command(localize)
main.add_command(nerf)
main.add_command(pipeline)
main.add_command(poses)
main.add_command(regress)
main.add_command(scene)
