//! The escape.v1.Policy service over a [`Server`]: unary and streaming Act, Info.

use super::*;

#[derive(Clone)]
pub struct PolicySvc(pub Arc<Server>);

type ActStream = Pin<Box<dyn Stream<Item = Result<ActResponse, Status>> + Send>>;

#[tonic::async_trait]
impl PolicyRpc for PolicySvc {
    type ActStreamStream = ActStream;

    async fn act(&self, req: Request<ActRequest>) -> Result<Response<ActResponse>, Status> {
        self.0.act(req.get_ref()).map(Response::new)
    }

    async fn act_stream(&self, req: Request<Streaming<ActRequest>>) -> Result<Response<ActStream>, Status> {
        let server = Arc::clone(&self.0);
        // A bad request is answered in the stream (ActResponse.error) and the stream goes
        // on: a robot's stream is not dropped for one bad scan. A transport error ends it.
        let out = req.into_inner().map(move |r| match r {
            Ok(r) => Ok(server.act(&r).unwrap_or_else(|e| ActResponse {
                // A request the codec marked as unusable has no seq of its own.
                seq: if escape_proto::codec::unusable_act_request(&r).is_some() { 0 } else { r.seq },
                error: format!("{:?}: {}", e.code(), e.message()),
                ..ActResponse::default()
            })),
            Err(e) => Err(e),
        });
        Ok(Response::new(Box::pin(out)))
    }

    async fn info(&self, _: Request<PolicyInfoRequest>) -> Result<Response<PolicyInfo>, Status> {
        Ok(Response::new(self.0.info()))
    }
}
