"""CLI commands of the 'policy' area: `ldmctl policy export RUN DIR` (a reference policy as rl-zoo3 publishes it)."""

from __future__ import annotations

import typer

from ldm_core.cli.common import EndpointOption, RegionOption, StoreOption, dns_names, fail, out


def register(app: typer.Typer) -> None:
    """Add this area's commands to the CLI."""
    policy_app = typer.Typer(help="Reference policies of finished runs.", no_args_is_help=True)
    app.add_typer(policy_app, name="policy")

    @policy_app.command("export")
    def export(
        run: str = typer.Argument(..., help="reference-run id (runs/<id>/ in the store)", callback=dns_names),
        directory: str = typer.Argument(..., help="local folder to write the model repository files into"),
        store: StoreOption = "./ldm-store",
        endpoint: EndpointOption = None,
        region: RegionOption = None,
    ) -> None:
        """Write the run's SB3 policy as `<algo>-<env>.zip` with config.yml, args.yml, env_kwargs.yml,
        results.json, train_eval_metrics.zip and a model card: what huggingface_sb3 / rl-zoo3 publish and load."""
        from ldm_core.autorl.zoo import PolicyExportError, export_policy
        from ldm_core.data.shards import load_manifest
        from ldm_core.storage import ObjectNotFound, open_store

        st = open_store(store, endpoint=endpoint, region=region)
        try:
            manifest = load_manifest(st, run)
            path = export_policy(st, manifest, directory)
        except (ObjectNotFound, PolicyExportError) as exc:
            fail(str(exc), code=2)
        out.print(f"{run} ({manifest.candidate} on {manifest.env_id}) → {path}", highlight=False)
