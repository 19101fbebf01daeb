"""mkdocs hook: the command line page gets each command's --help, from the installed click app."""

import click

MARKER = "<!-- cli-help -->"


def on_page_markdown(markdown, page, config, files):
    if MARKER not in markdown:
        return markdown
    from rewardrisk.cli import cli  # the package registers every command

    sections = []
    with click.Context(cli, info_name="rewardrisk", terminal_width=100) as root:
        sections.append(f"## rewardrisk\n\n```text\n{cli.get_help(root)}\n```")
        for name in cli.list_commands(root):
            command = cli.get_command(root, name)
            with click.Context(command, info_name=name, parent=root, terminal_width=100) as ctx:
                sections.append(f"## rewardrisk {name}\n\n```text\n{command.get_help(ctx)}\n```")
    return markdown.replace(MARKER, "\n\n".join(sections))
