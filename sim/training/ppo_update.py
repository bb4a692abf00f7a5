"""The PPO update process (``PpoRecipe.overlap``): ``python -m sim.training.ppo_update``, started by
``sim.training.ppo.UpdateProcess``, reads pickled batches on stdin and answers the updated weights on
stdout. Its own stdout is the answers' alone: anything else printed goes to stderr."""

from __future__ import annotations

import os
import sys

from sim.training.ppo import update_worker


def main() -> None:
    out = os.fdopen(os.dup(sys.stdout.fileno()), "wb")  # the answers' channel
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # a stray print cannot corrupt it
    update_worker(sys.stdin.buffer, out)


if __name__ == "__main__":
    main()
