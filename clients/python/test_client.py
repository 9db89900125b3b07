"""Tests of dillo_client.py against a running `dillo serve` (the Rust test suite starts one and runs
this file with DILLO_SERVE_URL set). Standard library only: python3 -m unittest test_client."""
import os
import subprocess
import sys
import unittest

import socket
import threading

import dillo_client
from dillo_client import (DilloClient, DilloError, DilloInvalidRequest, DilloRateLimited,
                          DilloServerError, DilloTimeout, DilloUnauthorized, DilloUnavailable)

HERE = os.path.dirname(os.path.abspath(__file__))
URL = os.environ.get("DILLO_SERVE_URL")
# Set when the server under test was started with a bearer token.
TOKEN = os.environ.get("DILLO_SERVE_TOKEN")


@unittest.skipUnless(URL, "set DILLO_SERVE_URL to a running dillo serve")
class ClientTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.client = DilloClient(URL, timeout=60, token=TOKEN)
        cls.info = cls.client.info()

    def request(self, n=3):
        d, c = self.info["latent_dim"], self.info["chunk_dim"]
        latent = [((i * 7) % 11) / 11.0 - 0.5 for i in range(d)]
        cands = [[((i * 3 + j) % 5) / 5.0 - 0.4 for i in range(c)] for j in range(n)]
        return latent, cands

    def test_health_and_info(self):
        self.assertEqual(self.client.health()["status"], "ok")
        for key in ("student_id", "latent_dim", "chunk_dim", "tasks", "defaults", "limits"):
            self.assertIn(key, self.info)

    def test_evaluate_gives_a_verdict_per_candidate_and_a_selection(self):
        latent, cands = self.request(4)
        a = self.client.evaluate(latent, cands)
        self.assertEqual(len(a["candidates"]), 4)
        self.assertIn(a["selected"], range(4))
        for c in a["candidates"]:
            self.assertIn(c["verdict"], ("positive", "negative"))
            self.assertTrue(0.0 <= c["p_positive"] <= 1.0)
        # Same inputs, same verdicts.
        b = self.client.evaluate(latent, cands)
        self.assertEqual([c["p_positive"] for c in a["candidates"]], [c["p_positive"] for c in b["candidates"]])

    def test_nested_chunks_equal_flat_chunks(self):
        k, ad = self.info["k"], self.info["action_dim"]
        latent, cands = self.request(2)
        nested = [[c[r * ad:(r + 1) * ad] for r in range(k)] for c in cands]
        a = self.client.evaluate(latent, cands)
        b = self.client.evaluate(latent, nested)
        self.assertEqual(a["candidates"], b["candidates"])

    def test_selected_description(self):
        if not self.info["describes"]:
            self.skipTest("judge gives no descriptions")
        latent, cands = self.request(3)
        a = self.client.evaluate(latent, cands, descriptions="selected")
        described = [c["index"] for c in a["candidates"] if c["description"] is not None]
        self.assertEqual(described, [a["selected"]])

    def test_errors_name_the_field(self):
        latent, cands = self.request(2)
        with self.assertRaises(DilloInvalidRequest) as e:
            self.client.evaluate(latent[:-1], cands)
        self.assertEqual(e.exception.status, 400)
        self.assertEqual(e.exception.param, "latent")
        self.assertIn("D_z", e.exception.message)
        self.assertTrue(e.exception.request_id, "the service's request id comes with the error")
        with self.assertRaises(DilloError) as e:
            self.client.evaluate(latent, [c[:-1] for c in cands])
        self.assertEqual(e.exception.param, "candidates")
        with self.assertRaises(DilloError) as e:
            self.client.evaluate(latent, cands, selection="best")
        self.assertEqual(e.exception.param, "selection")
        with self.assertRaises(DilloError) as e:  # refused before sending
            self.client.evaluate([float("nan")] + latent[1:], cands)
        self.assertIsNone(e.exception.status)

    def test_unreachable_server(self):
        with self.assertRaises(DilloUnavailable) as e:
            DilloClient("http://127.0.0.1:9", timeout=2).health()
        self.assertIn("cannot reach", str(e.exception))

    def test_the_token_is_required_exactly_when_the_server_has_one(self):
        bare = DilloClient(URL, timeout=60)
        self.assertEqual(bare.health()["status"], "ok")  # health is open either way
        if TOKEN is None:
            self.assertIn("latent_dim", bare.info())
            return
        with self.assertRaises(DilloUnauthorized) as e:
            bare.info()
        self.assertEqual(e.exception.status, 401)
        with self.assertRaises(DilloUnauthorized) as e:
            DilloClient(URL, timeout=60, token=TOKEN + "x").info()
        self.assertEqual(e.exception.status, 401)

    def test_a_silent_server_raises_dillo_timeout(self):
        listener = socket.socket()
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        port = listener.getsockname()[1]
        accepted = []
        t = threading.Thread(target=lambda: accepted.append(listener.accept()), daemon=True)
        t.start()
        with self.assertRaises(DilloTimeout):
            DilloClient(f"http://127.0.0.1:{port}", timeout=0.5).health()
        for conn, _ in accepted:
            conn.close()
        listener.close()

    def test_each_status_has_its_exception_type(self):
        cases = [(400, DilloInvalidRequest), (413, DilloInvalidRequest), (422, DilloInvalidRequest),
                 (401, DilloUnauthorized), (408, DilloTimeout), (429, DilloRateLimited),
                 (500, DilloServerError), (503, DilloUnavailable)]
        for status, kind in cases:
            e = dillo_client._error_for(status, "m", None, "id-1", 2.0)
            self.assertIs(type(e), kind, status)
            self.assertIsInstance(e, DilloError)
            self.assertEqual((e.status, e.request_id), (status, "id-1"))
        self.assertEqual(dillo_client._error_for(429, "m", None, None, 2.0).retry_after, 2.0)

    def test_example_loop_runs(self):
        out = subprocess.run([sys.executable, os.path.join(HERE, "example_loop.py"), "--url", URL,
                              "--decisions", "3", "--deadline-ms", "30000"],
                             capture_output=True, text=True, timeout=120)
        self.assertEqual(out.returncode, 0, out.stderr)
        self.assertIn("3 decisions", out.stdout)


if __name__ == "__main__":
    unittest.main()
