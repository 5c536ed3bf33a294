apiVersion: v1
kind: Service
metadata:
  name: lkalert
  labels:
    app.kubernetes.io/name: lkalert
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: lkalert
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
