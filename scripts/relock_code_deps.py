"""Rewrite dvc.lock's code and SPEC dependencies for the code as it stands, with DVC's own hashing.

For a change checked to leave every stage's outputs as they are when the stages' runs are not in this
checkout's DVC cache (`dvc commit` needs them). Each stage's lock entry is rewritten from dvc.yaml: every dep
present here is hashed anew (a dep that dvc.yaml added gets an entry, one it dropped loses its entry), as is
every committed output (`cache: false`, in git); params and cached outputs keep their lock values, and an
output that dvc.yaml moved to another stage keeps its hash. A stage whose lock entry would have no output
hash (never run) is left out of the lock, as DVC leaves it.

    .venv/bin/python scripts/relock_code_deps.py
"""

from dvc.dependency import ParamsDependency
from dvc.repo import Repo
from dvc.stage.serialize import to_lockfile
from dvc.utils.serialize import dump_yaml, load_yaml

LOCK = "dvc.lock"


def locked_outs(lock: dict) -> dict[str, dict]:
    """out path -> its lock entry, whichever stage held it."""
    return {o["path"]: o for entry in lock["stages"].values() for o in entry.get("outs", [])}


def order(old: dict):
    """dvc.yaml's order of stage definitions; inside a matrix, the old lock's order (new entries last)."""
    groups = list(load_yaml("dvc.yaml")["stages"])
    before = list(old["stages"])

    def key(item):
        name = item[0]
        return groups.index(name.split("@")[0]), before.index(name) if name in before else len(before), name

    return key


def main() -> None:
    old = load_yaml(LOCK)
    outs = locked_outs(old)
    stages = {}
    for stage in Repo(".").index.stages:
        for dep in stage.deps:
            if not isinstance(dep, ParamsDependency) and dep.exists:
                dep.save()
        for out in stage.outs:
            if not out.use_cache and out.exists:  # a committed output: the lock says what git holds
                out.save()
            elif not out.hash_info and out.def_path in outs:
                entry = outs[out.def_path]
                out.hash_info = type(out.hash_info)(entry["hash"], entry[entry["hash"]])
                out.meta = type(out.meta).from_dict(entry)
        for param in stage.deps:
            if isinstance(param, ParamsDependency) and not param.hash_info:
                param.save()
        if all(o.hash_info for o in stage.outs):
            stages.update(to_lockfile(stage))
    changed = sorted(k for k in stages if stages[k] != old["stages"].get(k))
    dump_yaml(LOCK, {"schema": old["schema"], "stages": dict(sorted(stages.items(), key=order(old)))})
    print(f"{len(changed)} of {len(stages)} stages relocked: {', '.join(changed) or 'none'}")


if __name__ == "__main__":
    main()
