"""The operator runbook (docs/operations.md), run with the real grpcurl against a real server.

The runbook is the section of docs/operations.md between `<!-- runbook:begin -->` and
`<!-- runbook:end -->`. Each ```console block holds commands (`$ ...`, continued by a
trailing backslash or inside a '...' string) and, after each, the output it
gives.
This test starts metaadapt-server on 127.0.0.1 (port 0, a fresh SQLite
file, plaintext on loopback), runs every command in order with bash (stdout
and stderr together, as a terminal shows them), and compares what each
printed with what the page shows. Both sides are masked first: the
server's address becomes $SERVER, and times, durations, rates, sizes, ids,
versions, secrets and fractional numbers become placeholders. A line `...`
on the page stands for any number of lines (a stream's middle). So a
runbook that drifts from the code fails the suite, and the page's
commands are the ones tested: there is no second copy.

Commands see $SERVER, $DATA, and $JOB and $TOKEN_ID: the last jobId and tokenId an
earlier command printed. The server's data folder (its database and
--backup_dir=$DATA/backups) prints as $DATA.

usage: /usr/bin/python3 runbook_test.py --grpcurl=PATH --bin_dir=DIR [--bin_dir=DIR ...]
           --server=PATH --runbook=docs/operations.md [--update]
  --update rewrites the page's outputs with what the commands print now
  (keeping each block's `...` where it was).
"""
import argparse
import difflib
import os
import re
import signal
import subprocess
import sys
import tempfile
import time

BEGIN, END = "<!-- runbook:begin -->", "<!-- runbook:end -->"

# "key": value pairs whose value differs from run to run: times, sizes,
# rates and means (a double that happens to be whole prints as an integer,
# so fractional masking alone would not catch it), ids, versions, secrets.
MASKED_KEYS = re.compile(
    r'"(\w*(?:Time|TimeNs|Ns|Bytes|Seconds|SecondsLeft|Version)|\w*Per[A-Z]\w*|mean\w*|version|bytes|jobId|tokenId|bearer|'
    r'iteration|effectiveSampleSize|pages|\w*Transactions\w*)": ("(?:[^"\\]|\\.)*"|-?[0-9][0-9.eE+-]*)')
# Values in free text.
MASKS = [
    (re.compile(r"127\.0\.0\.1:\d+"), "$SERVER"),
    (re.compile(r"\b(?:world-model|adapt|train)-\d{10,}-\d+\b"), "<job>"),
    (re.compile(r"\bmta_[0-9a-f]+_[0-9a-f]+\b"), "<bearer>"),
    (re.compile(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(?:\.\d+)?Z"), "<time>"),
    # Nanoseconds since the epoch (2001 to 2286), e.g. in an exported steps.csv.
    (re.compile(r"\b1\d{18}\b"), "<time_ns>"),
    (re.compile(r"\biteration \d+"), "iteration <n>"),
    (re.compile(r"\b\d+ steps/s\b"), "<n> steps/s"),
    (re.compile(r"-?\b\d+\.\d+(?:[eE][-+]?\d+)?\b|-?\b\d+[eE][-+]?\d+\b"), "<num>"),
]


def mask(line):
    line = MASKED_KEYS.sub(lambda m: f'"{m.group(1)}": <masked>', line)
    for pattern, replacement in MASKS:
        line = pattern.sub(replacement, line)
    return line.rstrip()


class Command:
    def __init__(self, text, line, expected):
        self.text = text          # the command, continuation lines joined with "\n"
        self.line = line          # page line of its "$ "
        self.expected = expected  # page lines of its output
        self.output = None        # what it printed


def parse(page_lines):
    """The runbook's commands, and where the section starts and ends."""
    try:
        begin = page_lines.index(BEGIN)
        end = page_lines.index(END)
    except ValueError:
        sys.exit(f"runbook: the page has no {BEGIN} ... {END} section")
    commands, i = [], begin + 1
    while i < end:
        if page_lines[i].strip() != "```console":
            i += 1
            continue
        i += 1
        current = None
        while i < end and page_lines[i].strip() != "```":
            text = page_lines[i]
            if text.startswith("$ "):
                first, parts = i, [text[2:]]
                # Continued by a trailing backslash, or inside a '...' string.
                while (parts[-1].endswith("\\") or "\n".join(parts).count("'") % 2 == 1) and i + 1 < end:
                    i += 1
                    parts.append(page_lines[i])
                current = Command("\n".join(parts), first + 1, [])
                commands.append(current)
            elif current is not None:
                current.expected.append(text)
            else:
                sys.exit(f"runbook line {i + 1}: output before any command in a console block")
            i += 1
        i += 1
    return commands, begin, end


def matches(expected, actual):
    """expected (masked) against actual (masked); a '...' line matches any run of lines."""
    while expected and expected[0] != "...":
        if not actual or expected[0] != actual[0]:
            return False
        expected, actual = expected[1:], actual[1:]
    if not expected:
        return not actual
    return any(matches(expected[1:], actual[i:]) for i in range(len(actual) + 1))


def messages(lines):
    """The top-level JSON objects grpcurl printed (each from a '{' line to a
    '}' line), as [first, end) line ranges."""
    out, start = [], None
    for i, line in enumerate(lines):
        if line == "{":
            start = i
        elif line == "}" and start is not None:
            out.append((start, i + 1))
            start = None
    return out


def abbreviate(expected, actual):
    """actual, with the page's '...' kept at the same place (for --update).
    A block that starts with '...' keeps a stream's last message and what
    follows it (an error): the earlier messages are progress, and how many
    there are (and whether the first finds the job queued or running)
    depends on timing."""
    if "..." not in expected:
        return actual
    if expected[0] == "...":
        objects = messages(actual)
        if len(objects) < 2:
            return actual
        return ["..."] + actual[objects[-1][0]:]
    k = expected.index("...")
    head, tail = k, len(expected) - k - 1
    if head + tail >= len(actual):
        return actual
    return actual[:head] + ["..."] + (actual[len(actual) - tail:] if tail else [])


def start_server(binary, tmp):
    port_file = os.path.join(tmp, "port")
    log = open(os.path.join(tmp, "server.log"), "w")
    process = subprocess.Popen([binary, f"--db={tmp}/db.sqlite", "--listen=127.0.0.1:0", f"--port_file={port_file}",
                                "--insecure", "--job_threads=1", f"--backup_dir={tmp}/backups"], stdout=log,
                               stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        if process.poll() is not None:
            sys.exit(f"runbook: the server exited ({process.returncode}): {open(log.name).read()}")
        if os.path.exists(port_file) and open(port_file).read().strip():
            return process, int(open(port_file).read().strip())
        time.sleep(0.05)
    process.kill()
    sys.exit("runbook: the server did not write its port within 20 s")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--grpcurl", required=True)
    parser.add_argument("--server", required=True)
    parser.add_argument("--bin_dir", action="append", default=[])
    parser.add_argument("--runbook", required=True, help="the page with the runbook (docs/operations.md)")
    parser.add_argument("--update", action="store_true")
    args = parser.parse_args()
    if not os.access(args.grpcurl, os.X_OK):
        sys.exit(f"runbook: no grpcurl at '{args.grpcurl}' (deploy/install_deps.sh installs it)")

    with open(args.runbook) as f:
        page = f.read().split("\n")
    commands, begin, end = parse(page)
    if not commands:
        sys.exit("runbook: the section has no commands")

    tmp = tempfile.mkdtemp(prefix="metaadapt-runbook-")
    server, port = start_server(args.server, tmp)
    env = dict(os.environ)
    env["PATH"] = os.pathsep.join([os.path.dirname(os.path.abspath(args.grpcurl))] +
                                  [os.path.abspath(d) for d in args.bin_dir] + [env.get("PATH", "")])
    env["SERVER"] = f"127.0.0.1:{port}"
    env["DATA"] = tmp
    failures = []
    try:
        for command in commands:
            started = time.monotonic()
            run = subprocess.run(["bash", "-c", command.text], cwd=tmp, env=env, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True, timeout=180)
            lines = run.stdout.rstrip("\n").split("\n") if run.stdout.strip() else []
            command.output = [re.sub(r"127\.0\.0\.1:\d+", "$SERVER", l.replace(tmp, "$DATA")).rstrip() for l in lines]
            for key, var in (("jobId", "JOB"), ("tokenId", "TOKEN_ID")):
                found = re.findall(rf'"{key}": "([^"]+)"', run.stdout)
                if found:
                    env[var] = found[-1]
            print(f"runbook:{command.line}: {time.monotonic() - started:5.2f} s  {command.text.splitlines()[0][:90]}")
            if not args.update and not matches([mask(l) for l in command.expected], [mask(l) for l in command.output]):
                diff = "\n".join(difflib.unified_diff([mask(l) for l in command.expected],
                                                      [mask(l) for l in command.output], "runbook (masked)",
                                                      "printed (masked)", lineterm=""))
                failures.append(f"runbook line {command.line}: `{command.text}` printed what the runbook does not "
                                f"show:\n{diff}")
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()

    if args.update:
        out, i = page[:begin + 1], begin + 1
        by_line = {c.line: c for c in commands}
        while i < end:
            command = by_line.get(i + 1)
            if command is None:
                out.append(page[i])
                i += 1
                continue
            parts = command.text.split("\n")
            out.extend(["$ " + parts[0]] + parts[1:])
            out.extend(abbreviate(command.expected, command.output))
            i += len(parts) + len(command.expected)
        out.extend(page[end:])
        with open(args.runbook, "w") as f:
            f.write("\n".join(out))
        print(f"runbook: {len(commands)} outputs written to {args.runbook}")
        return 0
    for failure in failures:
        print(failure, file=sys.stderr)
    print(f"runbook: {len(commands) - len(failures)} of {len(commands)} commands print what the runbook shows")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
