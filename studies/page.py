"""A study's results page: `tee(__file__)` copies everything the study prints, under the
command that ran it, to studies/results/<study>.md (written as it goes; a rerun replaces it)."""
import atexit
import shlex
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


class _Tee:
    def __init__(self, stream, page):
        self.stream, self.page = stream, page

    def write(self, text):
        self.page.write(text)
        self.page.flush()
        return self.stream.write(text)

    def flush(self):
        self.stream.flush()


def tee(study_file: str, results: Path = RESULTS, suffix: str = "") -> Path:
    """Start the page of the study `study_file` (its `__file__`) in `results`, named by its
    stem and `suffix` (a run that writes another page of the study); returns its path."""
    stem = Path(study_file).stem
    results.mkdir(exist_ok=True)
    path = results / f"{stem}{suffix}.md"
    page = path.open("w")
    page.write(f"# {stem}{suffix}\n\nWritten by `python studies/{stem}.py {shlex.join(sys.argv[1:])}` "
               "(docs/studies.md reads it).\n\n```\n")
    atexit.register(lambda: (page.write("```\n"), page.close()))
    sys.stdout = _Tee(sys.stdout, page)
    return path
