"""Copy a training run's checkpoint (last.pt and the side files it names) while the run may be
writing the next one: last.pt first, then exactly the files that copy names, again from the
start if one was removed meanwhile (the run's next save completed). Also config.json and
log.csv. Sourced through collect.sh; exit status 1 if no complete copy could be made.

    python3 examples/gpu/copy_checkpoint.py RUN_DIR DEST_DIR
"""

from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path

from banet.train import checkpoint_files


def copy_checkpoint(run: Path, dest: Path, attempts: int = 5) -> bool:
    """Copy ``run``'s checkpoint into ``dest`` (replaced whole); False if none was complete."""
    partial = dest.with_name(dest.name + ".partial")
    for _ in range(attempts):
        shutil.rmtree(partial, ignore_errors=True)
        partial.mkdir(parents=True)
        try:
            shutil.copy2(run / "last.pt", partial / "last.pt")
            for f in checkpoint_files(partial / "last.pt")[1:]:
                shutil.copy2(run / f.name, partial / f.name)
        except FileNotFoundError:
            time.sleep(1.0)
            continue
        for name in ("config.json", "log.csv"):
            if (run / name).exists():
                shutil.copy2(run / name, partial / name)
        shutil.rmtree(dest, ignore_errors=True)
        partial.rename(dest)
        return True
    shutil.rmtree(partial, ignore_errors=True)
    return False


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(f"usage: {sys.argv[0]} RUN_DIR DEST_DIR")
    sys.exit(0 if copy_checkpoint(Path(sys.argv[1]), Path(sys.argv[2])) else 1)
