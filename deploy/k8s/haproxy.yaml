# HAProxy in front of the replicas: deploy/haproxy/haproxy.cfg with the fixed
# `server` lines replaced by a server-template over the headless Service
# (everything else is the tested file). Robots connect to the `tacsushi`
# Service (port 50051).
apiVersion: v1
kind: ConfigMap
metadata:
  name: tacsushi-haproxy
data:
  haproxy.cfg: |
    global
        log stderr format raw local0 info
        maxconn 4096
    resolvers cluster
        parse-resolv-conf
        hold valid 5s
    defaults
        mode http
        log global
        option httplog
        timeout connect 2s
        timeout client 1h
        timeout server 1h
        timeout http-keep-alive 1h
        timeout http-request 10s
        timeout queue 5s
        timeout check 1s
        retries 3
        option redispatch 1
    frontend tacsushi
        bind 0.0.0.0:50051 proto h2
        default_backend policy
    backend policy
        balance leastconn
        option httpchk
        http-check send meth GET uri /ready ver HTTP/1.1 hdr Host tacsushi
        http-check expect status 200
        # Up to 16 replicas (the HPA's maxReplicas), found in the headless Service's DNS.
        server-template policy 16 tacsushi-server.default.svc.cluster.local:50051 resolvers cluster init-addr none proto h2 check port 9464 inter 1s fastinter 250ms downinter 1s rise 2 fall 2
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: tacsushi-haproxy
  labels: {app.kubernetes.io/name: tacsushi-haproxy}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: tacsushi-haproxy}
  template:
    metadata:
      labels: {app.kubernetes.io/name: tacsushi-haproxy}
    spec:
      containers:
        - name: haproxy
          # Debian-based HAProxy 2.6, the version tests/balancer.rs runs.
          image: haproxytech/haproxy-debian:2.6
          args: ["-f", "/usr/local/etc/haproxy/haproxy.cfg"]
          ports:
            - {name: grpc, containerPort: 50051}
          livenessProbe:
            tcpSocket: {port: 50051}
            periodSeconds: 10
          volumeMounts:
            - {name: config, mountPath: /usr/local/etc/haproxy, readOnly: true}
      volumes:
        - name: config
          configMap: {name: tacsushi-haproxy}
---
apiVersion: v1
kind: Service
metadata:
  name: tacsushi
spec:
  # Per TCP connection is fine here: HAProxy, not this Service, balances streams.
  type: ClusterIP
  selector: {app.kubernetes.io/name: tacsushi-haproxy}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
