"""``bddoia query AUDIT "SQL"``: read-only SQL over an audit's DuckDB database.

A thin adapter over :func:`reports.db.run_query`; never imports torch.
"""

from __future__ import annotations

import json
from pathlib import Path

import click

from bddoia_tools.errors import ConfigError


def _value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def _params(ctx: click.Context, param: click.Parameter, values: tuple[str, ...]) -> dict:
    out = {}
    for v in values:
        name, sep, val = v.partition("=")
        if not sep or not name.strip().isidentifier():
            raise click.BadParameter(f"{v!r}: expected NAME=VALUE (used as $NAME)", ctx=ctx,
                                     param=param)
        out[name.strip()] = _value(val)
    return out


@click.command("query")
@click.argument("audit", type=click.Path(path_type=Path))
@click.argument("sql", required=False)
@click.option("--param", "params", multiple=True, callback=_params, metavar="NAME=VALUE",
              help="Bind $NAME in the query to VALUE (numbers are typed); repeatable.")
@click.option("--format", "fmt", type=click.Choice(["table", "csv", "json"]), default="table",
              show_default=True, help="Output format.")
@click.option("--max-rows", type=click.IntRange(min=0), default=200, show_default=True,
              help="Rows printed in table format (0 = all).")
@click.option("--list", "list_canned", is_flag=True, help="List the canned queries and exit.")
def query(audit: Path, sql: str | None, params: dict, fmt: str, max_rows: int,
          list_canned: bool) -> None:
    """Run read-only SQL (or a canned query by name) on AUDIT/audit.duckdb.

    SQL may name the tables label_scores, image_scores, reweighting, augmentation_candidates,
    ambiguity, thresholds, labels, manifest, splits and the joined views. Statements that write
    (INSERT, UPDATE, DELETE, CREATE, DROP, ATTACH, INSTALL, LOAD, COPY, SET, writing PRAGMAs)
    are refused. A name from `--list` runs reports/sql/NAME.sql.

    \b
    Example:
      bddoia query OUT/audit "SELECT rule, count(*) FROM reweighting GROUP BY rule"
      bddoia query OUT/audit "SELECT * FROM ambiguity WHERE kind = $k LIMIT 5" --param k=rule_violation
      bddoia query OUT/audit ambiguous_per_label --format csv > per_label.csv
    """
    from reports.db import canned_description, canned_queries, run_query

    canned = canned_queries()
    if list_canned:
        for name, path in canned.items():
            click.echo(f"{name:24s} {canned_description(path)}")
        return
    if not sql:
        raise click.UsageError("give SQL or a canned query name (see --list)")
    if sql.strip() in canned:
        sql = canned[sql.strip()].read_text(encoding="utf-8")
    elif " " not in sql.strip() and sql.strip().isidentifier():
        raise ConfigError(f"{sql!r} is neither SQL nor a canned query; canned queries: "
                          f"{', '.join(canned)}")
    df = run_query(audit, sql, params or None)
    if fmt == "csv":
        click.echo(df.to_csv(index=False), nl=False)
    elif fmt == "json":
        click.echo(json.dumps(json.loads(df.to_json(orient="records")), indent=2))
    else:
        import pandas as pd

        shown = df if max_rows == 0 else df.head(max_rows)
        with pd.option_context("display.max_columns", None, "display.width", 200,
                               "display.max_colwidth", 80):
            click.echo(shown.to_string(index=False) if len(shown) else "(no rows)")
        if len(shown) < len(df):
            click.echo(f"... {len(df) - len(shown)} more rows (--max-rows 0 for all)")
        click.echo(f"({len(df)} rows)", err=True)
