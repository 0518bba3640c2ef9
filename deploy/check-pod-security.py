"""Checks rendered Kubernetes manifests (`kubectl kustomize ...` output, on stdin or in
files) against the Pod Security Standards "restricted" profile, as the admission
controller would (https://kubernetes.io/docs/concepts/security/pod-security-standards/,
the baseline rules and the restricted ones on top), plus this project's own rules:
readOnlyRootFilesystem, automountServiceAccountToken false, a namespace labelled to
enforce "restricted", and probes on every long-running container. There is no API server
here to ask, so the profile's rules are written out below, one function each.

Usage: kubectl kustomize deploy/k8s/base | python3 deploy/check-pod-security.py
Exits 1 naming every violation (kind/name, container, rule)."""
import sys

import yaml

BASELINE_CAPS = {
    "AUDIT_WRITE", "CHOWN", "DAC_OVERRIDE", "FOWNER", "FSETID", "KILL", "MKNOD", "NET_BIND_SERVICE",
    "SETFCAP", "SETGID", "SETPCAP", "SETUID", "SYS_CHROOT",
}
RESTRICTED_VOLUMES = {"configMap", "csi", "downwardAPI", "emptyDir", "ephemeral", "persistentVolumeClaim", "projected", "secret"}
SAFE_SYSCTLS = {
    "kernel.shm_rmid_forced", "net.ipv4.ip_local_port_range", "net.ipv4.ip_unprivileged_port_start",
    "net.ipv4.tcp_syncookies", "net.ipv4.ping_group_range", "net.ipv4.ip_local_reserved_ports",
    "net.ipv4.tcp_keepalive_time", "net.ipv4.tcp_fin_timeout", "net.ipv4.tcp_keepalive_intvl",
    "net.ipv4.tcp_keepalive_probes",
}
WORKLOADS = {"Deployment", "StatefulSet", "DaemonSet", "ReplicaSet", "Job"}


def pod_spec(doc):
    kind = doc.get("kind")
    if kind == "Pod":
        return doc.get("spec", {})
    if kind in WORKLOADS:
        return doc["spec"]["template"].get("spec", {})
    if kind == "CronJob":
        return doc["spec"]["jobTemplate"]["spec"]["template"].get("spec", {})
    return None


def check_pod(spec, v):
    psc = spec.get("securityContext") or {}
    for f in ("hostNetwork", "hostPID", "hostIPC"):
        if spec.get(f):
            v(f"{f} is true")
    for vol in spec.get("volumes") or []:
        kinds = [k for k in vol if k != "name"]
        if "hostPath" in kinds:
            v(f"volume {vol['name']}: hostPath")
        if not set(kinds) <= RESTRICTED_VOLUMES:
            v(f"volume {vol['name']}: type {kinds} is not allowed by restricted")
    for s in psc.get("sysctls") or []:
        if s.get("name") not in SAFE_SYSCTLS:
            v(f"sysctl {s.get('name')} is not in the safe set")
    if psc.get("runAsUser") == 0:
        v("pod runAsUser is 0")
    if spec.get("automountServiceAccountToken") is not False:
        v("automountServiceAccountToken is not false (project rule)")
    containers = (spec.get("containers") or []) + (spec.get("initContainers") or []) + (spec.get("ephemeralContainers") or [])
    for c in containers:
        sc = c.get("securityContext") or {}
        name = c.get("name")

        def cv(msg, name=name):
            v(f"container {name}: {msg}")

        if sc.get("privileged"):
            cv("privileged")
        if c.get("ports") and any(p.get("hostPort") for p in c["ports"]):
            cv("hostPort")
        if (sc.get("windowsOptions") or {}).get("hostProcess") or (psc.get("windowsOptions") or {}).get("hostProcess"):
            cv("hostProcess")
        if sc.get("procMount", "Default") != "Default":
            cv("procMount is not Default")
        se = sc.get("seLinuxOptions") or {}
        if se.get("user") or se.get("role") or se.get("type") not in (None, "", "container_t", "container_init_t", "container_kvm_t"):
            cv("seLinuxOptions not allowed")
        caps = sc.get("capabilities") or {}
        added = set(caps.get("add") or [])
        if not added <= BASELINE_CAPS:
            cv(f"adds capabilities {sorted(added - BASELINE_CAPS)} (baseline)")
        if not added <= {"NET_BIND_SERVICE"}:
            cv(f"adds capabilities {sorted(added)} (restricted allows NET_BIND_SERVICE only)")
        if "ALL" not in (caps.get("drop") or []):
            cv("capabilities.drop does not include ALL")
        if sc.get("allowPrivilegeEscalation") is not False:
            cv("allowPrivilegeEscalation is not false")
        run_as_non_root = sc.get("runAsNonRoot", psc.get("runAsNonRoot"))
        if run_as_non_root is not True:
            cv("runAsNonRoot is not true (pod or container)")
        if sc.get("runAsUser") == 0:
            cv("runAsUser is 0")
        seccomp = (sc.get("seccompProfile") or psc.get("seccompProfile") or {}).get("type")
        if seccomp not in ("RuntimeDefault", "Localhost"):
            cv(f"seccompProfile is {seccomp!r}, not RuntimeDefault or Localhost")
        if sc.get("readOnlyRootFilesystem") is not True:
            cv("readOnlyRootFilesystem is not true (project rule)")
        if c in (spec.get("containers") or []) and not (c.get("readinessProbe") and c.get("livenessProbe")):
            cv("no readiness and liveness probe (project rule)")


def main():
    paths = sys.argv[1:]
    texts = [open(p).read() for p in paths] if paths else [sys.stdin.read()]
    docs = [d for t in texts for d in yaml.safe_load_all(t) if d]
    problems, pods, namespaces = [], 0, []
    for d in docs:
        where = f"{d.get('kind')}/{d.get('metadata', {}).get('name')}"
        if d.get("kind") == "Namespace":
            labels = d.get("metadata", {}).get("labels") or {}
            namespaces.append(where)
            if labels.get("pod-security.kubernetes.io/enforce") != "restricted":
                problems.append(f"{where}: not labelled pod-security.kubernetes.io/enforce=restricted")
        spec = pod_spec(d)
        if spec is None:
            continue
        pods += 1
        check_pod(spec, lambda msg, where=where: problems.append(f"{where}: {msg}"))
    if not namespaces:
        problems.append("no Namespace in the manifests (the restricted label lives on it)")
    if pods == 0:
        problems.append("no pod templates in the manifests")
    for p in problems:
        print(f"pod security: {p}")
    if problems:
        sys.exit(1)
    print(f"pod security: {pods} pod templates pass the restricted profile (and the project's rules); {', '.join(namespaces)} enforces it")


if __name__ == "__main__":
    main()
