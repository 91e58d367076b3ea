"""The deployment files in deploy/, checked as far as this machine can.

- systemd: `systemd-analyze verify` accepts the unit (with ExecStart pointed
  at the built binary) and `systemd-analyze security --offline` rates its
  sandbox at most 2.0 ("OK"); skipped where systemd-analyze is absent.
- Kubernetes: the manifests parse as YAML into a headless Service, a client
  Service and a StatefulSet whose selector, labels, serviceName, ports,
  gRPC probes and volume claim fit together.
- The container file: a Debian 12 build stage and a runtime stage that
  installs the package of every shared library the server binary needs.
- Every server flag that the unit, the manifests and the container file
  pass is a flag the built server knows.

usage: /usr/bin/python3 deploy_test.py SOURCE_DIR SERVER_BINARY
"""
import os
import re
import shutil
import subprocess
import sys
import tempfile
import unittest

import yaml

SOURCE, SERVER = sys.argv[1], sys.argv[2]
DEPLOY = os.path.join(SOURCE, "deploy")


def read(path):
    with open(path) as f:
        return f.read()


def server_flags():
    out = subprocess.run([SERVER, "--helpfull"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True).stdout
    return set(re.findall(r"--([a-z_]+) ", out))


def flags_in(text):
    return set(re.findall(r"--([a-z_]+)=", text))


class DeployTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.known = server_flags()
        assert "listen" in cls.known and "backup_dir" in cls.known, "--helpfull did not list the server's flags"

    def test_systemd_unit_verifies_and_is_sandboxed(self):
        unit = read(os.path.join(DEPLOY, "systemd", "metaadapt-server.service"))
        self.assertEqual(flags_in(unit) - self.known, set(), "flags the server does not know")
        analyze = shutil.which("systemd-analyze")
        if analyze is None:
            self.skipTest("systemd-analyze is not installed here")
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "metaadapt-server.service")
            with open(path, "w") as f:
                f.write(unit.replace("/usr/local/bin/metaadapt-server", os.path.abspath(SERVER)))
            verify = subprocess.run([analyze, "verify", path], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    text=True)
            complaints = [l for l in verify.stdout.splitlines() if "metaadapt-server" in l]
            self.assertEqual(verify.returncode, 0, verify.stdout)
            self.assertEqual(complaints, [], verify.stdout)
            security = subprocess.run([analyze, "security", "--offline=true", path], stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True)
            level = re.search(r"Overall exposure level for \S+: ([0-9.]+)", security.stdout)
            self.assertIsNotNone(level, security.stdout[-2000:])
            self.assertLessEqual(float(level.group(1)), 2.0, security.stdout[-2000:])

    def test_kubernetes_manifests_fit_together(self):
        docs = [d for d in yaml.safe_load_all(read(os.path.join(DEPLOY, "k8s", "metaadapt.yaml"))) if d]
        kinds = sorted(d["kind"] for d in docs)
        self.assertEqual(kinds, ["Service", "Service", "StatefulSet"])
        services = {d["metadata"]["name"]: d for d in docs if d["kind"] == "Service"}
        sts = next(d for d in docs if d["kind"] == "StatefulSet")
        spec = sts["spec"]
        self.assertIn(spec["serviceName"], services)
        self.assertEqual(services[spec["serviceName"]]["spec"]["clusterIP"], "None", "the governing Service is headless")
        labels = spec["template"]["metadata"]["labels"]
        for key, value in spec["selector"]["matchLabels"].items():
            self.assertEqual(labels.get(key), value)
        for service in services.values():
            for key, value in service["spec"]["selector"].items():
                self.assertEqual(labels.get(key), value)
        container = spec["template"]["spec"]["containers"][0]
        ports = {p["name"]: p["containerPort"] for p in container["ports"]}
        args = " ".join(container["args"])
        self.assertEqual(flags_in(args) - self.known, set(), "flags the server does not know")
        self.assertIn(f"--listen=0.0.0.0:{ports['grpc']}", args)
        self.assertIn(f":{ports['metrics']}", re.search(r"--metrics_listen=\S+", args).group(0))
        for probe in ("readinessProbe", "livenessProbe"):
            self.assertEqual(container[probe]["grpc"]["port"], ports["grpc"], probe)
        for service in services.values():
            for port in service["spec"]["ports"]:
                self.assertIn(port["targetPort"], ports)
        claims = {c["metadata"]["name"] for c in spec["volumeClaimTemplates"]}
        mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
        self.assertIn("data", claims)
        db = re.search(r"--db=(\S+)", args).group(1)
        self.assertTrue(db.startswith(mounts["data"] + "/"), "the database lives on the replica's volume")
        self.assertTrue(container["securityContext"]["readOnlyRootFilesystem"])

    def test_container_installs_every_library_the_server_needs(self):
        text = read(os.path.join(DEPLOY, "container", "Containerfile"))
        stages = re.findall(r"^FROM (\S+)", text, re.M)
        self.assertEqual(stages[0].split(" ")[0], "debian:12")
        self.assertEqual(stages[-1], "debian:12")
        runtime = text[text.rindex("FROM "):]
        entry = re.search(r"ENTRYPOINT \[(.*?)\]", runtime, re.S).group(1)
        self.assertEqual(flags_in(entry) - self.known, set(), "flags the server does not know")
        packages = set(re.findall(r"\b(lib[a-z0-9+.\-]+|ca-certificates)\b", runtime.split("rm -rf")[0]))
        needed = re.findall(r"\(NEEDED\).*\[(.+)\]",
                            subprocess.run(["readelf", "-d", SERVER], stdout=subprocess.PIPE, text=True).stdout)
        self.assertGreater(len(needed), 5)
        base = {"libc6", "libstdc++6", "libgcc-s1"}  # in every Debian image
        # What apt installs with the listed packages: a library a listed one
        # depends on comes with it (a sanitizer build links zlib and re2
        # directly, a release build through gRPC).
        closure = set(packages)
        depends = subprocess.run(
            ["apt-cache", "depends", "--recurse", "--no-recommends", "--no-suggests", "--no-conflicts",
             "--no-breaks", "--no-replaces", "--no-enhances", *sorted(packages)],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True).stdout
        closure |= set(re.findall(r"Depends: <?([a-z0-9+.\-]+)", depends))
        closure |= {p.split(":")[0] for p in re.findall(r"^([a-z0-9+.\-:]+)$", depends, re.M)}
        missing = {}
        for lib in needed:
            # The runtime of an asan or tsan build of the server; the
            # container builds a release one.
            if re.match(r"lib(asan|ubsan|tsan|lsan)\.so", lib):
                continue
            found = subprocess.run(["dpkg", "-S", f"*/{lib}"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                   text=True).stdout
            owners = {line.split(":")[0] for line in found.splitlines() if line}
            if not owners & (closure | base):
                missing[lib] = sorted(owners)
        self.assertEqual(missing, {}, "libraries whose package the runtime stage does not install")


if __name__ == "__main__":
    unittest.main(argv=[sys.argv[0]])
