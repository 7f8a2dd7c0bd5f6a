# What faces the outside: the gateway, and the search adapter's public listener for the
# signed image links SerpAPI fetches (/v1/images/ alone; its search API never). Needs an
# ingress controller (ingress-nginx here: its namespace is what networkpolicy.yaml lets
# in) and a TLS certificate in the Secret hypereyes-tls (e.g. from cert-manager). Set the
# host, and PUBLIC_BASE_URL in config.yaml to https://<host>.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: hypereyes
  labels:
    app.kubernetes.io/part-of: hypereyes
  annotations:
    # Images and run requests can be large (GATEWAY_MAX_BODY_BYTES: 20 MB).
    nginx.ingress.kubernetes.io/proxy-body-size: 20m
    # Runs last up to minutes; event streams longer (SSE with keep-alives every 15 s).
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-buffering: "off"
spec:
  ingressClassName: nginx
  tls:
    - hosts: [hypereyes.example.com]
      secretName: hypereyes-tls
  rules:
    - host: hypereyes.example.com
      http:
        paths:
          - path: /v1/images/
            pathType: Prefix
            backend:
              service:
                name: search-adapter-public
                port:
                  name: public
          - path: /
            pathType: Prefix
            backend:
              service:
                name: gateway
                port:
                  name: http
