#!/usr/bin/env python3
"""Fetches http://ADDR/metrics and parses it with the Prometheus client's own text parser
(an independent reader). Prints JSON: {name: [type, value]} per metric family; exits
non-zero if the text does not parse. Usage: read_metrics.py ADDR"""
import json
import sys
import urllib.request

from prometheus_client.parser import text_string_to_metric_families

text = urllib.request.urlopen("http://%s/metrics" % sys.argv[1], timeout=5).read().decode()
out = {}
for fam in text_string_to_metric_families(text):
    samples = list(fam.samples)
    value = samples[0].value if samples else None
    if fam.type == "histogram":
        # Buckets must be cumulative and end at +Inf == _count; the value is _count.
        buckets = [s.value for s in samples if s.name.endswith("_bucket")]
        count = [s.value for s in samples if s.name.endswith("_count")][0]
        inf = [s.value for s in samples if s.name.endswith("_bucket") and s.labels["le"] == "+Inf"][0]
        if buckets != sorted(buckets) or inf != count:
            sys.exit("%s: buckets not cumulative or +Inf != _count: %s" % (fam.name, samples))
        value = count
    out[fam.name] = [fam.type, value, bool(fam.documentation)]
print(json.dumps(out))
