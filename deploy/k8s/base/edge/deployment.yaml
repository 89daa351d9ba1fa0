# The edge service: `uavedge edge serve` (NMPC, Eq. 2, with the delay-compensating estimator, Eq. 3-6) on UDP
# port 7000, the same command as docker compose runs (docker/edge-run.sh).
#
# A Deployment, not a StatefulSet: the edge keeps no state on disk and needs no stable pod name. Its only state
# is in memory, one session per UAV (warm start, estimator, mission), and a UAV rebuilds it with a new hello
# when it meets a new edge process. The redundant pair is two Deployments (edge-a, edge-b), each with its own
# Service, that a UAV lists both of; not one Deployment with two replicas behind one Service.
#
# Sizing, for a fleet of 20 UAVs at 20 Hz per pod (in the pair, each edge is sized to carry the whole fleet
# alone, since it must when the other one is down). Figures from `uavedge bench edge` and from /proc/PID/status
# of `uavedge edge serve` (solver rti, N = 40) on the project's 2-core CI machine:
#   cpu    the edge spends 2.2 ms of CPU per command (the whole process: solves, estimator, datagrams, time
#          sync; bench edge, 20 UAVs: 2.18 ms with one worker, 2.14 with two; the 30-minute soak: 2.25 ms)
#            20 UAVs x 20 commands/s x 2.2 ms                                     = 0.88 CPU
#          + probes: one healthcheck run costs 0.10 s of CPU (a python start and one time_sync exchange);
#            readiness every 5 s, liveness every 15 s: 0.10/5 + 0.10/15           = 0.03 CPU
#                                                                                 = 0.91 CPU
#          -> requests = limits = 2 CPU, 46 % busy on average, with --workers 2 so that both cores solve
#          (one process's solves share one compiled NMPC and run one at a time: one core at most). The bench
#          held 30 UAVs on 2 cores with 0.28 % missed 50 ms deadlines with two workers (8.7 % with one),
#          its clients sharing those cores. The headroom absorbs the
#          bursts when many UAVs' ticks line up: a limit near the average would let the CFS quota throttle the
#          container for the rest of a 100 ms period, i.e. two control periods without commands.
#          Whole CPUs with requests == limits give the Guaranteed QoS class: exclusive cores under the kubelet's
#          static CPU manager policy, and the last pods to be evicted under node pressure.
#   memory VmRSS measured in the 30-minute soak (scripts/soak --minutes 30 --uavs 20, --workers 2): the
#          supervisor 52.6 MB, each worker 65.2 / 66.3 MB with its 10 sessions (every session shares its
#          process's one compiled NMPC, so a session costs its warm start and estimator only), flat over the
#          30 minutes (growth 0.6 % at most)                                      = 184 MB
#          + twice the fleet's sessions (a restarted UAV's old session lives until the 10 s idle timeout),
#            2.3 MB each at most (measured before the build was shared)           ~  46 MB
#          + two probe processes at once (readiness and liveness), 22 MB each     =  44 MB
#                                                                                 = 274 MB
#          -> requests = limits = 384Mi (40 % above that).
# A bigger fleet per pod: scale cpu by 44 m per UAV (keep it at or below ~60 % of the limit) and memory by
# 2.3 MB x 2 per UAV, and set --workers to the CPU count; or run more edges (more pairs).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: edge
  labels:
    app.kubernetes.io/name: uavedge
    app.kubernetes.io/component: edge
    app.kubernetes.io/part-of: uavedge
spec:
  # One pod per Deployment. More replicas behind one Service work too (sessionAffinity: ClientIP keeps each UAV
  # on one pod), as long as the UAVs reach the cluster with distinct source addresses.
  replicas: 1
  revisionHistoryLimit: 3
  # A new pod must have answered its probes for 5 s before the old one is stopped.
  minReadySeconds: 5
  strategy:
    # Never fewer ready pods than replicas during a rollout: the new pod starts (and must be ready) before the
    # old one stops. The node needs room for one more pod (2 CPU, 384Mi) meanwhile.
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: uavedge
      app.kubernetes.io/component: edge
  template:
    metadata:
      labels:
        app.kubernetes.io/name: uavedge
        app.kubernetes.io/component: edge
        app.kubernetes.io/part-of: uavedge
    spec:
      # The edge never talks to the API server and resolves no service name.
      automountServiceAccountToken: false
      enableServiceLinks: false
      # The edge stops cleanly on SIGTERM (it closes its sessions and prints its stats line within a second);
      # 15 s as in docker-compose.yml's stop_grace_period.
      terminationGracePeriodSeconds: 15
      securityContext:
        # The image has no USER (it would run as root): run it as an unprivileged uid/gid. The key file is
        # group-readable by fsGroup (see the volume's defaultMode).
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # A pod on a node that stopped answering is replaced after 30 s, not the default 300 s: with one edge that
      # is the length of the outage (the UAVs fly onboard meanwhile).
      tolerations:
        - key: node.kubernetes.io/not-ready
          operator: Exists
          effect: NoExecute
          tolerationSeconds: 30
        - key: node.kubernetes.io/unreachable
          operator: Exists
          effect: NoExecute
          tolerationSeconds: 30
      containers:
        - name: edge
          # Pinned: the version of the uavedge package the image was built from (pyproject.toml), never
          # "latest". IfNotPresent, so that an image loaded into the nodes without a registry
          # (kind load, ctr import) is used as it is.
          image: uavedge-edge:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["uavedge", "edge", "serve"]
          args:
            - --bind
            - 0.0.0.0:7000
            - --key-file
            - /run/uavedge/key.hex
            # Two edge processes on the one port (SO_REUSEPORT, each UAV stays on one), one per CPU of the limit,
            # under a supervisor that restarts a dead one. The default (0) would find the same 2 from the
            # container's cgroup CPU quota; it is explicit here so that the sizing below reads with it.
            - --workers
            - "2"
          env:
            # The uid has no home in the image; the only writable place is the /tmp emptyDir.
            - name: HOME
              value: /tmp
            - name: TMPDIR
              value: /tmp
          ports:
            - name: uav-udp
              containerPort: 7000
              protocol: UDP
          resources:
            requests:
              cpu: "2"
              memory: 384Mi
            limits:
              cpu: "2"
              memory: 384Mi
          # UDP has no tcpSocket or httpGet probe: every probe runs the image's authenticated healthcheck, the
          # one docker compose uses (docker/healthcheck.py): one HMAC-authenticated time_sync request to the
          # edge's port, exit 0 on a valid reply within --timeout. Each probe has its own random uav_id
          # ("healthcheck-" + 8 hex digits), so it never touches a UAV's session and two probes never collide. timeoutSeconds covers the python start (0.1 s) and the reply wait.
          startupProbe:
            # The edge listens 0.3 s after it starts here; up to 60 s on a slow or busy node.
            exec:
              command: ["python3", "/opt/uavedge/docker/healthcheck.py", "127.0.0.1:7000", "/run/uavedge/key.hex",
                        "--timeout", "2"]
            periodSeconds: 2
            timeoutSeconds: 5
            failureThreshold: 30
          readinessProbe:
            # Out of the Service's endpoints within ~10 s of not answering.
            exec:
              command: ["python3", "/opt/uavedge/docker/healthcheck.py", "127.0.0.1:7000", "/run/uavedge/key.hex",
                        "--timeout", "2"]
            periodSeconds: 5
            timeoutSeconds: 5
            successThreshold: 1
            failureThreshold: 2
          livenessProbe:
            # Restarted after ~45 s of no answer. Lenient on purpose: a restart drops every session (the UAVs
            # go onboard), and time_sync is answered by the event loop at once even when the solvers are busy,
            # so a missed reply or two is not a hung process.
            exec:
              command: ["python3", "/opt/uavedge/docker/healthcheck.py", "127.0.0.1:7000", "/run/uavedge/key.hex",
                        "--timeout", "2"]
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 3
          securityContext:
            runAsNonRoot: true
            allowPrivilegeEscalation: false
            privileged: false
            # The edge writes nothing to disk (checked with strace: no file opened for writing, CasADi included);
            # logs go to stderr. /tmp is an emptyDir in case a library wants scratch space.
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: key
              mountPath: /run/uavedge
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        # The 256-bit key (64 hex characters) that authenticates every datagram, from the Secret the operator
        # creates (deploy/k8s/README.md); the repository holds no key. Read once at start: after rotating the
        # Secret, `kubectl -n uavedge rollout restart deployment`.
        - name: key
          secret:
            secretName: uavedge-key
            optional: false
            defaultMode: 288  # = 0440 octal (JSON and some YAML parsers have no octal): owner and group read
            items:
              - key: key.hex
                path: key.hex
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
