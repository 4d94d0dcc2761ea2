"""Subscribe to errxfer's corrected plots from another machine: python subscribe.py tls/HOST:7447"""

import json
import os
import sys

import zenoh

conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps(sys.argv[1:2] or ["tcp/127.0.0.1:7447"]))
conf.insert_json5("scouting/multicast/enabled", "false")
if "ERRXFER_USER" in os.environ:  # a router with access control: e.g. the `remote` reader
    auth = {"user": os.environ["ERRXFER_USER"], "password": os.environ["ERRXFER_PASSWORD"]}
    conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
if "ERRXFER_TLS_ROOT_CA" in os.environ:  # a tls/ endpoint (the deployment's): trust its CA
    ca = os.environ["ERRXFER_TLS_ROOT_CA"]
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(ca))
with zenoh.open(conf) as session:
    subscriber = session.declare_subscriber("errxfer/corrected/**")  # keep it: dropped = undeclared
    for sample in subscriber:
        plot = json.loads(sample.payload.to_bytes())
        print(
            plot["sensor_id"],
            plot["scan"],
            plot["target_id"],
            plot["status"],
            round(plot["range_m"], 1),
            round(plot["bearing_rad"], 5),
            flush=True,
        )
