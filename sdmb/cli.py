"""`sdmb`: one subcommand per pipeline stage. The Snakefile and dvc.yaml call only these.

Bad input ends with one sentence on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sdmb.core.errors import UserError
from sdmb.core.bounds import SEED_LIMIT


class _Parser(argparse.ArgumentParser):
    """argparse's own faults (a bad seed, a missing argument) end as every other does: one sentence, exit 2."""

    def error(self, message: str):
        raise UserError(f"{self.prog}: {message}; see `{self.prog} --help`.")


IMPORT_D4RL = "import-d4rl"  # a command of its own and, in the task's place, a form of `sdmb dataset` (issue 26)


def _seed(text: str) -> int:
    """A training seed: a non-negative integer (numpy, torch and the environments refuse negative ones)."""
    try:
        seed = int(text)
    except ValueError:
        seed = -1
    if seed < 0:
        raise argparse.ArgumentTypeError(f"the seed must be a non-negative integer, not {text!r}")
    if seed >= SEED_LIMIT:  # numpy's global seed takes [0, 2^32), as params.yaml's seeds do
        raise argparse.ArgumentTypeError(f"the seed must be less than 2^32 = {SEED_LIMIT}, not {text!r}")
    return seed


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="sdmb", description="SDMB reproducibility harness: one subcommand per pipeline stage.")
    parser.add_argument("--params", default="params.yaml", help="the configuration file (default: params.yaml)")
    parser.add_argument("--profile", default=None,
                        help="any profile of the params file, e.g. smoke, quick, paper (default: its 'profile'; `sdmb plan` with a wrong name lists them all)")
    parser.add_argument("--root", default=None,
                        help="the profile's artifact tree, a folder of its own: never a system folder, the home folder, a folder "
                             "holding the repository, its .git or another profile's tree (default: the repository root "
                             "for the frozen profile, else out/<profile>)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name: str, help: str, *positionals: str) -> argparse.ArgumentParser:
        command = sub.add_parser(name, help=help, description=help)
        for positional in positionals:
            command.add_argument(positional, type=_seed if positional == "seed" else str)
        return command

    add("tasks", "list the registered tasks")
    add("methods", "list the methods: built-in ones and those of installed plugins (entry points 'sdmb.methods')")
    plan = add("plan", "print, as JSON, what the profile runs and which tasks' data cannot be had now")
    plan.add_argument("--output", default=None, help="write the JSON to this file (atomically) instead")
    add("behaviour", "train the behaviour policies of a domain (for locally generated datasets)", "domain")
    dataset = add("dataset", "make or fetch a task's dataset into <root>/data/<task>/; "
                             f"`sdmb dataset {IMPORT_D4RL} FILE` converts D4RL's own file, as `sdmb {IMPORT_D4RL}` does", "task")
    dataset.add_argument("file", nargs="?", default=None, help=f"with {IMPORT_D4RL} in place of the task: D4RL's v2 HDF5 file")
    importer = add(IMPORT_D4RL, "convert D4RL's own v2 HDF5 file of a task into <root>/data/<task>/ (docs/ARTIFACTS.md)", "file")
    for command in (dataset, importer):
        command.add_argument("--task", dest="holds", default=None,
                             help="the task the D4RL file holds (default: from D4RL's file name, e.g. hopper_medium-v2.hdf5)")
    add("train", "train a method on a task with a seed", "task", "method", "seed")
    add("evaluate", "evaluate a trained checkpoint and write its metrics.json", "task", "method", "seed")
    add("energy", "count MACs and SOPs of a trained checkpoint and write its energy.json", "task", "method", "seed")
    add("tables", "aggregate every run into <root>/results/tables.md, tables.csv, figures and the manifest")
    add("appendix", "write <root>/paper/appendix.tex from the same numbers")
    publish = add("publish-study", "copy a study profile's reports into the frozen results/studies/<profile>/, which tables.md links")
    publish.add_argument("--merge", nargs="+", default=[], metavar="PROFILE",
                         help="other profiles whose runs join this one's robustness report (e.g. noise-eval0.1 noise-eval0.2)")
    add("record", "write the settings stamps and the record of what made each output, as Snakemake does after a run "
                  "(`dvc repro`'s last stage: a tree DVC made is then up to date for Snakemake)")
    add("timings", "print where the profile's time went: its jobs' benchmark files, summed per stage")
    resume = add("resume", "go on with the profile from its committed records: the missing runs' data, then the runs in "
                           "batches that each leave a record, then the tables (for profiles built across machines)")
    resume.add_argument("--cores", type=int, default=2)
    resume.add_argument("--batch", type=int, default=4, help="runs per Snakemake call, each recorded when it ends (default 4)")
    resume.add_argument("--tasks", nargs="+", default=(), metavar="TASK",
                        help="only these tasks' runs and data now, the others left for a later resume")
    resume.add_argument("--within", type=float, default=None, metavar="HOURS",
                        help="start no batch that would not end within this many hours, by the slowest batch so far")
    adopt = add("adopt", "move tasks whose runs are all recorded in a profile built on this one (mujoco-next) into this "
                         "profile's tree, with their records, once params.yaml lists them here (docs/MUJOCO.md)")
    adopt.add_argument("--from", dest="source", required=True, metavar="PROFILE", help="the profile whose tree holds the runs")
    adopt.add_argument("tasks", nargs="+", metavar="TASK")
    borrow = add("borrow", "copy behaviour policies from the profile this one is built on (its `base`, e.g. mujoco for "
                           "mujoco-next) into this profile's tree, with their records, instead of training them again")
    borrow.add_argument("domains", nargs="+", metavar="DOMAIN")
    reproduce = add("reproduce", "rerun the profile from nothing into its own tree and compare it with the frozen results")
    reproduce.add_argument("--into", default=None, help="the rerun's tree, a folder of its own as for --root (default: reproductions/<profile>)")
    reproduce.add_argument("--cores", type=int, default=2)
    reproduce.add_argument("--compare-only", action="store_true", help="compare an existing rerun without running anything")
    dvc = add("dvc-yaml", "write dvc.yaml for a profile (the stages of `dvc repro`)")
    dvc.add_argument("--output", default="dvc.yaml")
    artifacts = add("artifacts", "publish the artifacts dvc.lock records (docs/ARTIFACTS.md)")
    actions = artifacts.add_subparsers(dest="action", required=True, metavar="ACTION")
    export = actions.add_parser("export", help="write a DVC remote folder (and tarball) anyone can `dvc pull` from",
                                description="Write DEST: the DVC cache objects of every output dvc.lock records for "
                                            "the profile, SHA256SUMS and a README with the `sdmb artifacts import` lines.")
    export.add_argument("dest", help="a new folder for the bundle")
    export.add_argument("--profile", dest="artifacts_profile", default=None, metavar="PROFILE", help="the profile whose artifacts to export")
    export.add_argument("--tar", action="store_true", help="also write DEST.tar.gz and DEST.tar.gz.sha256")
    bring = actions.add_parser("import", help="check a bundle against dvc.lock, move its objects into the DVC cache, check them out",
                               description="Check every object of BUNDLE against the md5 dvc.lock (from git) records, move "
                                           "them into the DVC cache, and run `dvc checkout`; nothing enters the cache unchecked.")
    bring.add_argument("bundle", help="a bundle folder, its tarball, or a URL DVC can read (a remote folder, or a tarball)")
    bring.add_argument("--profile", dest="artifacts_profile", default=None, metavar="PROFILE", help="the profile whose artifacts to import")
    bring.add_argument("--timeout", type=float, default=None, metavar="SECONDS",
                       help="refuse a download that moves less than 64 KiB in this many seconds (default 30)")
    bring.add_argument("--max-bytes", type=int, default=None, metavar="BYTES",
                       help="refuse a bundle that downloads or unpacks to more than this (default 64 GiB)")
    return parser


def run(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from sdmb.pipeline import stages as pipeline
    from sdmb.pipeline.config import load_params

    if args.command == "tasks":
        from sdmb.data.tasks import TASKS

        for task in TASKS.values():
            print(f"{task.name:28s} {task.env_id:24s} {task.suite}")
        return 0
    if args.command == "methods":
        from sdmb.models.methods import available_methods, get_method, method_origin

        specs = [get_method(name) for name in available_methods()]  # loads every plugin: a broken one stops here
        for spec in specs:
            kind = "spiking" if spec.spiking else "-"
            print(f"{spec.name:20s} {kind:8s} {method_origin(spec.name):28s} {spec.description}")
        return 0

    params = load_params(args.params)
    profile, paths = pipeline.resolve(params, getattr(args, "artifacts_profile", None) or args.profile, args.root)
    if args.command == "plan":
        from sdmb.pipeline.plan_summary import plan_summary

        made = pipeline.plan(profile, paths).with_unavailable(pipeline.unavailable_tasks(profile, paths))
        print(plan_summary(params, profile, made), file=sys.stderr)
        planned = made.as_json()
        if args.output:
            from sdmb.core.io import write_json

            write_json(args.output, planned)
        else:
            print(json.dumps(planned, indent=2))
    elif args.command == "behaviour":
        pipeline.stage_behaviour(params, profile, args.domain, paths)
    elif args.command == IMPORT_D4RL or (args.command == "dataset" and args.task == IMPORT_D4RL):
        if args.file is None:
            raise UserError(f"`sdmb dataset {IMPORT_D4RL}` needs D4RL's file: `sdmb dataset {IMPORT_D4RL} hopper_medium-v2.hdf5`.")
        _import_d4rl(Path(args.file), args.holds, paths)
    elif args.command == "dataset":
        if args.file is not None or args.holds is not None:
            raise UserError(f"`sdmb dataset {args.task}` takes no file or --task: to convert D4RL's own file, run "
                            f"`sdmb dataset {IMPORT_D4RL} FILE`.")
        pipeline.stage_dataset(params, profile, args.task, paths)
    elif args.command == "train":
        pipeline.stage_train(params, profile, args.task, args.method, args.seed, paths)
    elif args.command == "evaluate":
        pipeline.stage_evaluate(params, profile, args.task, args.method, args.seed, paths)
    elif args.command == "energy":
        pipeline.stage_energy(params, profile, args.task, args.method, args.seed, paths)
    elif args.command == "tables":
        pipeline.stage_tables(params, profile, paths)
    elif args.command == "appendix":
        pipeline.stage_appendix(params, profile, paths)
    elif args.command == "record":
        pipeline.stage_record(params, profile, paths)
    elif args.command == "publish-study":
        from sdmb.core.layout import Paths
        from sdmb.pipeline.config import profile_bases
        from sdmb.reports.published import publish_study

        frozen = Paths.for_profile(params, params["paths"]["frozen_profile"])
        merged = {name: pipeline.resolve(params, name, None)[1] for name in args.merge}
        base = next(iter(profile_bases(params["profiles"], profile.name)), None)
        written = publish_study(paths, profile.name, frozen, merged, base)
        print(f"wrote {len(written)} files to {frozen.study_dir(profile.name)}; rebuild the frozen tables "
              "to link them: snakemake --cores 1 --forcerun tables results/tables.md")
    elif args.command == "timings":
        from sdmb.pipeline.timings import timings_markdown

        print(timings_markdown(paths))
    elif args.command == "resume":
        from sdmb.pipeline.calls import Pipeline
        from sdmb.pipeline.resume import resume

        if args.batch < 1 or args.cores < 1 or (args.within is not None and args.within <= 0):
            raise UserError("sdmb resume: --cores and --batch must be at least 1 and --within a positive number of hours.")
        resume(Pipeline(args.params, profile.name, args.root, args.cores), pipeline.plan(profile, paths), paths,
               args.batch, args.within, tasks=args.tasks)
    elif args.command == "adopt":
        from sdmb.pipeline.adopt import adopt

        source, source_paths = pipeline.resolve(params, args.source, None)
        if params["profiles"][source.name].get("base") != profile.name:
            raise UserError(f"sdmb adopt: profile '{args.source}' is not built on '{profile.name}' (its `base`): only a "
                            "profile with the same settings can hand its runs over.")
        moved = adopt(params, profile, paths, source.name, source_paths, args.tasks)
        print(f"moved {len(moved)} folders into {paths.root}; now `sdmb dvc-yaml` and `snakemake --cores 2 results/tables.md`")
    elif args.command == "borrow":
        from sdmb.pipeline.adopt import borrow

        base = params["profiles"][profile.name].get("base")
        if base is None:
            raise UserError(f"sdmb borrow: profile '{profile.name}' has no `base` to borrow from: run it under a profile "
                            "built on another one (mujoco-next).")
        frozen, frozen_paths = pipeline.resolve(params, base, None)
        copied = borrow(params, profile, paths, frozen.name, frozen_paths, args.domains)
        print(f"copied {len(copied)} into {paths.root} from profile '{frozen.name}'")
    elif args.command == "reproduce":
        from sdmb.pipeline.reproduce import reproduce

        print(reproduce(args.params, params, profile.name, paths, args.into, args.cores, args.compare_only)["verdict"])
    elif args.command == "dvc-yaml":
        from sdmb.pipeline.dvc_stages import write_dvc_yaml

        _, committed = write_dvc_yaml(params, profile, paths, args.output)
        if committed:
            print(f"committed {len(committed)} stages for DVC: Snakemake's record shows them up to date")
    elif args.command == "artifacts" and args.action == "import":
        from sdmb.pipeline.artifacts import Limits, import_bundle

        given = {"timeout": args.timeout, "max_bytes": args.max_bytes}
        summary = import_bundle(profile, paths, args.bundle, Limits(**{k: v for k, v in given.items() if v is not None}))
        print(f"imported {args.bundle}: {summary['outputs']} outputs checked against dvc.lock and checked out"
              + (f" ({summary['moved']} new objects in the DVC cache)" if summary["remote"] is None
                 else f" (fetched through the DVC remote '{summary['remote']}', verify = true)"))
    elif args.command == "artifacts":
        from sdmb.pipeline.artifacts import export

        summary = export(params, profile, paths, args.dest, tar=args.tar)
        print(f"wrote {args.dest}: {summary['objects']} objects, {summary['bytes'] / 1e6:.1f} MB"
              + (f"; {summary['tarball']}" if "tarball" in summary else "") + f" (see {args.dest}/README.md)")
    return 0


def _import_d4rl(file: Path, task: str | None, paths) -> None:
    from sdmb.data.d4rl import import_into

    info = import_into(file, task, paths.data)
    print(f"imported {file} into {paths.data / info['task']}: {info['episodes']} episodes, {info['steps']} steps "
          f"({info['origin']['dropped_partial_episode_steps']} steps of a trailing unfinished episode dropped)")


def main(argv: list[str] | None = None) -> None:
    try:
        sys.exit(run(argv))
    except UserError as error:
        print(f"sdmb: error: {error}".replace("\n", "\\n"), file=sys.stderr)  # one line, whatever names it quotes
        sys.exit(2)
    except KeyboardInterrupt:
        print("sdmb: interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
