"""A client in Python from the proto alone, with what Debian ships.

Generates Python stubs from proto/ with Debian's protoc (protobuf-compiler)
and grpc_python_plugin (protobuf-compiler-grpc), imports them with Debian's
python3-protobuf and python3-grpcio, checks that no field is named by a
Python keyword and that proto3 `optional` keeps presence, and talks to a real
server on 127.0.0.1 (port 0): create a task, record nothing, read it back.

usage: /usr/bin/python3 python_stubs_test.py PROTOC PLUGIN PROTO_DIR SERVER
"""
import keyword
import os
import subprocess
import sys
import tempfile
import time
import unittest

PROTOC, PLUGIN, PROTO_DIR, SERVER = sys.argv[1:5]
PROTOS = ["metaadapt/v1/demonstration.proto", "metaadapt/v1/training.proto", "metaadapt/v1/auth.proto",
          "metaadapt/v1/model.proto", "metaadapt/v1/world_model.proto", "metaadapt/v1/ops.proto"]


def read(path):
    with open(path) as f:
        return f.read().strip()


def generate(out):
    subprocess.run([PROTOC, f"-I{PROTO_DIR}", f"--python_out={out}", f"--grpc_out={out}",
                    f"--plugin=protoc-gen-grpc={PLUGIN}", *PROTOS], check=True)


class StubsTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory(prefix="metaadapt-pystubs-")
        generate(cls.tmp.name)
        sys.path.insert(0, cls.tmp.name)
        global demonstration_pb2, demonstration_pb2_grpc, training_pb2, model_pb2, world_model_pb2, auth_pb2
        from metaadapt.v1 import demonstration_pb2, demonstration_pb2_grpc, model_pb2, training_pb2
        from metaadapt.v1 import auth_pb2, world_model_pb2

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_no_field_or_method_is_a_python_keyword(self):
        bad = []

        def visit(message):
            for field in message.fields:
                if keyword.iskeyword(field.name):
                    bad.append(f"{message.full_name}.{field.name}")
            for nested in message.nested_types:
                visit(nested)

        for module in (demonstration_pb2, training_pb2, model_pb2, world_model_pb2, auth_pb2):
            for message in module.DESCRIPTOR.message_types_by_name.values():
                visit(message)
            for service in module.DESCRIPTOR.services_by_name.values():
                bad += [m.full_name for m in service.methods if keyword.iskeyword(m.name)]
        self.assertEqual(bad, [])

    def test_the_renamed_field_is_settable_by_its_name(self):
        p = training_pb2.AdaptParameters(test_gradient_weight=0.5)
        self.assertEqual(p.test_gradient_weight, 0.5)

    def test_optional_labels_keep_presence(self):
        step = demonstration_pb2.Step()
        self.assertFalse(step.HasField("expert_action"))
        step.expert_action = 0  # a label, not "unset"
        self.assertTrue(step.HasField("expert_action"))
        again = demonstration_pb2.Step.FromString(step.SerializeToString())
        self.assertTrue(again.HasField("expert_action"))
        self.assertEqual(again.expert_action, 0)

    def test_a_real_server_answers_the_generated_stubs(self):
        import grpc
        with tempfile.TemporaryDirectory(prefix="metaadapt-pyserver-") as d:
            port_file = os.path.join(d, "port")
            server = subprocess.Popen([SERVER, "--listen=127.0.0.1:0", "--insecure", f"--db={d}/db.sqlite",
                                       f"--port_file={port_file}"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                for _ in range(200):  # bounded: 20 s
                    if os.path.exists(port_file) and read(port_file):
                        break
                    time.sleep(0.1)
                port = read(port_file)
                with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
                    stub = demonstration_pb2_grpc.DemonstrationServiceStub(channel)
                    task = demonstration_pb2.Task(name="night", split=demonstration_pb2.SPLIT_TEST,
                                                  action_count=5)
                    created = stub.CreateTask(demonstration_pb2.CreateTaskRequest(task=task), timeout=10)
                    self.assertEqual(created.name, "night")
                    got = stub.GetTask(demonstration_pb2.GetTaskRequest(name="night"), timeout=10)
                    self.assertEqual(got.split, demonstration_pb2.SPLIT_TEST)
                    with self.assertRaises(grpc.RpcError) as missing:
                        stub.GetTask(demonstration_pb2.GetTaskRequest(name="atlantis"), timeout=10)
                    self.assertEqual(missing.exception.code(), grpc.StatusCode.NOT_FOUND)
                    self.assertIn("atlantis", missing.exception.details())
            finally:
                server.terminate()
                server.wait(timeout=30)


if __name__ == "__main__":
    unittest.main(argv=[sys.argv[0]], verbosity=2)
