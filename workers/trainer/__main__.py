"""`python -m workers.trainer`: the trainer service (a worker bound to the `train` queue)."""

from workers.cli import trainer

if __name__ == "__main__":
    trainer(prog_name="python -m workers.trainer")
