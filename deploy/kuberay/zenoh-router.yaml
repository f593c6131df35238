# The Zenoh router the learner and every actor pod connect to (tcp/trulyppo-zenoh:7447), with
# the same zenohd flags as docker-compose.yml's zenoh service (tests/deploy checks they agree).
# Config: ConfigMap trulyppo-zenoh-config (from deploy/zenoh/router.json5: usrpwd plus the
# access control of acl.json5); accepted usrpwd credentials: key credentials.txt of Secret
# trulyppo-zenoh (see raycluster.yaml's header).
#
# In-cluster only (ClusterIP). Actors outside the cluster need a tls/ endpoint published by a
# LoadBalancer or NodePort, with certificates - deploy/README.md, "Actors on other machines".
apiVersion: apps/v1
kind: Deployment
metadata:
  name: trulyppo-zenoh
  labels:
    app.kubernetes.io/name: trulyppo
    app.kubernetes.io/component: zenoh-router
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: trulyppo
      app.kubernetes.io/component: zenoh-router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: trulyppo
        app.kubernetes.io/component: zenoh-router
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 65534
        runAsGroup: 65534
        fsGroup: 65534
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: zenohd
          image: eclipse/zenoh:1.10.2 # = eclipse-zenoh in pyproject.toml
          args:
            - --config=/etc/zenoh/router.json5
            - --listen=tcp/0.0.0.0:7447
            - --no-multicast-scouting
            - --adminspace-permissions=none
            - --cfg=transport/auth/usrpwd/dictionary_file:"/run/zenoh/credentials.txt"
          env:
            - { name: RUST_LOG, value: info }
          ports:
            - { containerPort: 7447, name: zenoh, protocol: TCP }
          readinessProbe:
            tcpSocket: { port: zenoh }
            periodSeconds: 5
          livenessProbe:
            tcpSocket: { port: zenoh }
            periodSeconds: 20
          resources:
            requests: { cpu: 250m, memory: 128Mi }
            limits: { cpu: "1", memory: 512Mi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - { name: config, mountPath: /etc/zenoh, readOnly: true }
            - { name: users, mountPath: /run/zenoh, readOnly: true }
      volumes:
        - name: config
          configMap:
            name: trulyppo-zenoh-config
        - name: users
          secret:
            secretName: trulyppo-zenoh
            items:
              - { key: credentials.txt, path: credentials.txt }
            defaultMode: 0440 # group-readable: fsGroup 65534 is the group
---
apiVersion: v1
kind: Service
metadata:
  name: trulyppo-zenoh
  labels:
    app.kubernetes.io/name: trulyppo
    app.kubernetes.io/component: zenoh-router
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: trulyppo
    app.kubernetes.io/component: zenoh-router
  ports:
    - { name: zenoh, port: 7447, targetPort: zenoh, protocol: TCP }
