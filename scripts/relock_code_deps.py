"""Rewrite dvc.lock's entries for the code dependencies that changed, with DVC's own hashing; nothing else.

For a change checked to leave every stage's outputs as they are when the stages' runs are not in this
checkout's DVC cache (`dvc commit` needs them). Outputs, params and absent deps keep their lock entries.

    .venv/bin/python scripts/relock_code_deps.py
"""

import re

from dvc.dependency import ParamsDependency
from dvc.repo import Repo


def changed_deps(repo: Repo) -> dict[str, tuple[str, int, int | None]]:
    """path -> (md5, size, nfiles) for each present, non-params dep whose hash differs from the lock's."""
    new = {}
    for stage in repo.index.stages:
        for dep in stage.deps:
            if isinstance(dep, ParamsDependency) or dep.def_path in new or not dep.exists:
                continue
            old = dep.hash_info.value
            dep.save()
            if dep.hash_info.value != old:
                new[dep.def_path] = (dep.hash_info.value, dep.meta.size, dep.meta.nfiles)
    return new


def main() -> None:
    text = open("dvc.lock").read()
    for path, (md5, size, nfiles) in changed_deps(Repo(".")).items():
        entry = re.compile(
            rf"(- path: {re.escape(path)}\n(\s+)hash: md5\n\s+md5: )\S+(\n\s+size: )\d+(\n\s+nfiles: \d+)?"
        )

        def new_entry(m, md5=md5, size=size, nfiles=nfiles):
            tail = f"\n{m.group(2)}nfiles: {nfiles}" if nfiles is not None else ""
            return f"{m.group(1)}{md5}{m.group(3)}{size}{tail}"

        text, n = entry.subn(new_entry, text)
        print(f"{path}: {md5} in {n} entries")
    open("dvc.lock", "w").write(text)


if __name__ == "__main__":
    main()
