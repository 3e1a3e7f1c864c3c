"""Generate roff man pages from the Click definitions: ``python -m probetool.cli.manpages man/``.

The pages are a pure function of the command definitions (no dates), so a test can
regenerate them and fail when ``man/`` is stale.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from probetool import __version__

EXIT_STATUS = [("0", "success"), ("1", "processing failure"), ("2", "usage or input error"), ("130", "interrupted")]


def _escape(text: str) -> str:
    text = text.replace("\\", "\\e").replace("-", "\\-")
    return "\n".join(("\\&" + line) if line.startswith((".", "'")) else line for line in text.splitlines())


def _paragraphs(text: str) -> list[str]:
    """Split Click help text into roff paragraphs; ``\\b`` blocks keep their line breaks."""
    out: list[str] = []
    for block in (text or "").strip().split("\n\n"):
        lines = block.strip("\n").splitlines()
        if lines and lines[0].strip() == "\b":
            body = [ln for ln in lines[1:]]
            out.append(".nf\n" + _escape("\n".join(body)) + "\n.fi")
        else:
            out.append(_escape(" ".join(ln.strip() for ln in lines)))
    return out


def render_page(command: click.Command, ctx: click.Context, name: str) -> str:
    title = name.replace(" ", "-").upper()
    lines = [f'.TH "{title}" "1" "" "probetool {__version__}" "probetool manual"', ".SH NAME",
             f"{_escape(name.replace(' ', '-'))} \\- {_escape(command.get_short_help_str(limit=120))}",
             ".SH SYNOPSIS", f".B {_escape(name)}", _escape(" ".join(command.collect_usage_pieces(ctx)))]
    lines += [".SH DESCRIPTION"]
    for i, para in enumerate(_paragraphs(command.help or "")):
        lines += ([".PP"] if i else []) + [para]
    # Click keeps a command's help option from the first context that asked for it, so it is
    # written here from this context's names: the page does not depend on what ran before.
    help_option = command.get_help_option(ctx)
    records = [p.get_help_record(ctx) for p in command.get_params(ctx)
               if isinstance(p, click.Option) and p is not help_option]
    records = [r for r in records if r]
    if help_option is not None and ctx.help_option_names:
        records.append((", ".join(ctx.help_option_names), help_option.help or "Show this message and exit."))
    if records:
        lines.append(".SH OPTIONS")
        for opts, help_text in records:
            lines += [".TP", f"\\fB{_escape(opts)}\\fR", _escape(help_text or "")]
    if isinstance(command, click.Group):
        lines.append(".SH COMMANDS")
        for sub in command.list_commands(ctx):
            cmd = command.get_command(ctx, sub)
            lines += [".TP", f"\\fB{_escape(sub)}\\fR", _escape(cmd.get_short_help_str(limit=120)),
                      f"See \\fBprobetool\\-{_escape(sub)}\\fR(1)."]
    if command.epilog:
        lines.append(".SH EXAMPLES")
        lines += _paragraphs(command.epilog)
    lines.append(".SH EXIT STATUS")
    for code, meaning in EXIT_STATUS:
        lines += [".TP", f"\\fB{code}\\fR", meaning]
    if not isinstance(command, click.Group):
        lines += [".SH SEE ALSO", "\\fBprobetool\\fR(1)"]
    return "\n".join(lines) + "\n"


def render_all() -> dict[str, str]:
    """File name → page text for the group and every subcommand."""
    from probetool.cli import cli

    help_names = ["-h", "--help"]
    root = click.Context(cli, info_name="probetool", help_option_names=help_names)
    pages = {"probetool.1": render_page(cli, root, "probetool")}
    for name in cli.list_commands(root):
        command = cli.get_command(root, name)
        sub = click.Context(command, info_name=name, parent=root, help_option_names=help_names)
        pages[f"probetool-{name}.1"] = render_page(command, sub, f"probetool {name}")
    return pages


def write_all(directory: Path) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    pages = render_all()
    for stale in directory.glob("probetool*.1"):
        if stale.name not in pages:
            stale.unlink()
    written = []
    for name, text in pages.items():
        path = directory / name
        path.write_text(text, encoding="utf-8")
        written.append(path)
    return written


if __name__ == "__main__":
    target = Path(sys.argv[1] if len(sys.argv) > 1 else "man")
    for p in write_all(target):
        print(p)
